//! `kprl-sim-odrive`: two simulated ODrive axes in a process of their own, on a CAN bus hub
//! over a Unix datagram socket (`drivers::unix_bus`) standing in for the kernel's CAN. Start
//! it, then `kprl-run --backend sim --can-socket PATH` drives them; kill `kprl-run` (even
//! with SIGKILL) and these drives carry on as real ones would: what stops the wheels then is
//! the watchdog `kprl-run` wrote into them at start-up.
//!
//! The nodes are `drivers::odrive::SimOdriveNode`s (v0.6 by default, emulating
//! `SimFirmware::S1_0_6_10`, an ODrive S1 on 0.6.10): they start with their watchdog **off** (unless
//! `--watchdog-ms`), accept RxSdo writes only at that firmware's endpoint ids and answer
//! TxSdo read-backs; a disarmed wheel coasts at the friction deceleration, a braked one
//! follows the velocity ramp. Time is this process's monotonic clock, from its start.
//!
//! Outputs: `--log FILE` every frame on the bus in candump log format; `--trace FILE` one
//! line per node every 5 ms: `t_us node state axis_error vel_rev_s pos_rev input_vel
//! watchdog_ms last_feed_us` (watchdog_ms -1: off). Both are flushed every 10 ms and at exit
//! (SIGTERM / Ctrl-C, or `--run-ms`).
//!
//! SIGUSR1 cuts the cable between the hub's clients (kprl-run) and the drives: from then on
//! no frame passes either way and neither side gets an error, as with a CAN cable pulled
//! out between the host and the drives. The drives run on: their watchdog decides.

use anyhow::Context as _;
use clap::Parser;
use drivers::can::CanBus;
use drivers::inproc::{InProcBus, InProcConfig};
use drivers::odrive::{DriveGeometry, NodeId, ProtocolVersion, SimDrivePair, SimNodeConfig};
use drivers::unix_bus::UnixCanHub;
use runtime::clock::MonotonicClock;
use runtime::hal::Clock;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set by SIGUSR1: the cable between the clients and the drives is cut.
static CABLE_CUT: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigusr1(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    CABLE_CUT.store(true, Ordering::SeqCst);
}
use std::sync::Arc;
use std::time::Duration;

/// Simulated ODrive axes in their own process, on a Unix-socket CAN bus hub.
#[derive(Parser, Debug)]
#[command(name = "kprl-sim-odrive", version)]
struct Args {
    /// Path of the hub's socket (kprl-run --can-socket PATH).
    #[arg(long, value_name = "PATH")]
    socket: PathBuf,
    /// Candump log of every frame on the bus.
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    /// Node state every 5 ms (see the module docs).
    #[arg(long, value_name = "FILE")]
    trace: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    left_node: u8,
    #[arg(long, default_value_t = 1)]
    right_node: u8,
    /// Firmware generation: v0.6 (RxSdo, Get_Version) or v0.5.
    #[arg(long, default_value = "v0.6")]
    protocol: String,
    /// The drives' watchdog at power-up (default: off, as a fresh drive).
    #[arg(long, value_name = "MS")]
    watchdog_ms: Option<u64>,
    /// Exit after this long.
    #[arg(long, value_name = "MS")]
    run_ms: Option<u64>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let protocol = match args.protocol.as_str() {
        "v0.6" => ProtocolVersion::V0_6,
        "v0.5" => ProtocolVersion::V0_5,
        other => anyhow::bail!("--protocol {other:?}: give v0.6 or v0.5"),
    };
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))?;
    }
    // SAFETY: installs a handler that only stores to an atomic.
    unsafe {
        libc::signal(
            libc::SIGUSR1,
            on_sigusr1 as extern "C" fn(libc::c_int) as libc::sighandler_t,
        );
    }
    let clock = MonotonicClock::new();
    let bus = InProcBus::new(
        InProcConfig {
            tx_queue_len: 1000,
            rx_queue_len: 4096,
            bitrate: 500_000,
            ..InProcConfig::default()
        },
        clock.clone(),
    );
    if let Some(p) = &args.log {
        let f = std::fs::File::create(p).with_context(|| format!("--log {}", p.display()))?;
        bus.log_to("can0", Box::new(std::io::BufWriter::new(f)));
    }
    let mut trace = match &args.trace {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("--trace {}", p.display()))?,
        )),
        None => None,
    };
    let node = |n: u8| -> anyhow::Result<SimNodeConfig> {
        let id = NodeId::new(n).with_context(|| format!("node id {n}: 0..=63"))?;
        Ok(SimNodeConfig {
            protocol,
            watchdog_timeout: args.watchdog_ms.map(Duration::from_millis),
            ..SimNodeConfig::new(id)
        })
    };
    let mut bridge = bus.attach_with_rx_len("hub", 4096);
    let mut pair = SimDrivePair::on_bus(
        &bus,
        node(args.left_node)?,
        node(args.right_node)?,
        DriveGeometry::default(),
    );
    let mut hub = UnixCanHub::bind(&args.socket)
        .with_context(|| format!("--socket {}", args.socket.display()))?;
    println!("kprl-sim-odrive: listening on {}", args.socket.display());
    std::io::stdout().flush()?;
    let end = args
        .run_ms
        .map(|ms| clock.now() + Duration::from_millis(ms));
    let mut next_trace = clock.now();
    let mut next_flush = clock.now();
    while !stop.load(Ordering::SeqCst) && end.is_none_or(|e| clock.now() < e) {
        let cut = CABLE_CUT.load(Ordering::SeqCst);
        hub.poll(|f| {
            if !cut {
                let _ = bridge.try_send(&f);
            }
        });
        let now = clock.now();
        pair.step(now);
        while let Ok(Some(f)) = bridge.recv_timeout(Duration::ZERO) {
            if !cut {
                hub.broadcast(&f);
            }
        }
        if now >= next_trace {
            next_trace = now + Duration::from_millis(5);
            if let Some(t) = trace.as_mut() {
                for n in [&pair.left, &pair.right] {
                    writeln!(
                        t,
                        "{} {} {} {:#010x} {:.5} {:.5} {:.5} {} {}",
                        now.as_nanos() / 1000,
                        n.config().node.get(),
                        n.axis_state(),
                        n.axis_error(),
                        n.vel_rev_s(),
                        n.pos_rev(),
                        n.input_vel(),
                        n.watchdog().map_or(-1, |d| d.as_millis() as i64),
                        n.last_feed().as_nanos() / 1000,
                    )?;
                }
            }
        }
        if now >= next_flush {
            next_flush = now + Duration::from_millis(10);
            if let Some(t) = trace.as_mut() {
                t.flush()?;
            }
            let _ = bus.flush_log();
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    if let Some(t) = trace.as_mut() {
        t.flush()?;
    }
    drop(pair);
    drop(bridge);
    bus.drain_wire();
    bus.flush_log()
        .map_err(|k| anyhow::anyhow!("writing the bus log: {k:?}"))?;
    Ok(())
}
