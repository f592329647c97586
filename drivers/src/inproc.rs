//! An in-process CAN bus that behaves like a real one, for tests and the simulator.
//!
//! [`InProcBus`] is the wire; each node attaches an [`InProcPort`] (which implements
//! [`CanBus`]). What it models, because real buses do it and the drive code must cope:
//! - a bounded transmit queue per port ([`InProcConfig::tx_queue_len`], default 10 like
//!   Linux's `txqueuelen`): a full queue is [`CanError::WouldBlock`];
//! - wire time: a frame occupies the bus for its bit count at [`InProcConfig::bitrate`], so
//!   frames are delivered only once the bus clock has moved past their end of frame, and are
//!   timestamped with that instant; arbitration picks the lowest id among waiting frames;
//! - a bounded receive queue per port: overflow drops the frame and counts it
//!   ([`BusStats::rx_dropped`]);
//! - bus-off per port ([`InProcBus::inject_bus_off`] / [`InProcBus::restart`]): the port
//!   neither sends nor receives, and frames already in its transmit queue stay there and go
//!   out after the restart unless discarded, as with a real controller;
//! - optionally a kernel-owned transmit queue ([`InProcConfig::kernel_tx_queue`]): as with
//!   SocketCAN, [`CanBus::discard_pending_tx`] cannot reach it, and only
//!   [`CanBus::flush_link`] (the link taken down and up) empties it. Linux may also drop the
//!   qdisc when bus-off turns the carrier off, but only once its link-watch work has run
//!   (up to a second later, so a `restart-ms` restart can come first) and never the
//!   controller's own buffers: the model keeps the frames, the case the drive code must handle;
//! - every other attached port sees a sent frame (no echo to the sender, like SocketCAN's
//!   default of `recv_own_msgs = 0`);
//! - closing a port (dropping it) does not recall what it already queued: frames accepted by
//!   `try_send` still go out on the wire, as a kernel CAN queue keeps transmitting after the
//!   socket is closed. When the last handle to the bus goes away (end of the process, or
//!   unwinding from a panic) the wire runs on until every queued frame is out, so the drive
//!   base's drop-guard stop is on the wire and in the log, timestamped when it would have
//!   completed.
//!
//! [`InProcBus::log_to`] writes every frame that completes on the wire in candump log format
//! (`(seconds.micros) IFACE ID#DATA`, the bus's timestamps), for `kprl-run --can-log`. The log
//! is buffered and flushed when the last bus handle is dropped (also while unwinding).
//!
//! Time comes from the [`Clock`] given to [`InProcBus::new`] — normally a
//! `runtime::clock::SimClock` that the test advances, which makes every run deterministic.

use crate::can::{BusState, BusStats, CanBus, CanError, CanFrame};
use core::time::Duration;
use runtime::hal::Clock;
use runtime::msg::Instant;
use std::collections::VecDeque;
use std::io::Write;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

/// Settings of an [`InProcBus`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InProcConfig {
    /// Frames a port may have waiting for the wire (Linux default `txqueuelen` is 10).
    pub tx_queue_len: usize,
    /// Frames a port may hold unread before new ones are dropped.
    pub rx_queue_len: usize,
    /// Bit rate in bit/s; sets how long each frame occupies the wire.
    pub bitrate: u32,
    /// The transmit queue is the kernel's, as with SocketCAN: `discard_pending_tx` cannot
    /// reach it (returns 0); `flush_link` empties it.
    pub kernel_tx_queue: bool,
    /// `flush_link` is allowed (SocketCAN: the process has `CAP_NET_ADMIN`). When false it
    /// fails with [`CanError::FlushRefused`], as without the capability.
    pub link_flush_permitted: bool,
}

impl Default for InProcConfig {
    fn default() -> Self {
        InProcConfig {
            tx_queue_len: 10,
            rx_queue_len: 256,
            bitrate: 500_000,
            kernel_tx_queue: false,
            link_flush_permitted: true,
        }
    }
}

/// Index of a port on its bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PortId(pub usize);

struct Port {
    name: &'static str,
    attached: bool,
    rx_cap: usize,
    tx: VecDeque<(Instant, CanFrame)>,
    rx: VecDeque<CanFrame>,
    state: BusState,
    stats: BusStats,
    /// The next `try_send` fails with this OS error ([`InProcBus::fail_next_send`]).
    fail_next_send: Option<i32>,
}

impl Port {
    /// The controller comes back error-active (restart after bus-off, or a link down/up).
    fn restart(&mut self, now: Instant) {
        if self.state == BusState::BusOff {
            self.stats.restart_count += 1;
            // What waited through the bus-off goes out from now on, not back-dated.
            for (queued, _) in self.tx.iter_mut() {
                *queued = (*queued).max(now);
            }
        }
        self.state = BusState::ErrorActive;
    }
}

struct InFlight {
    port: usize,
    frame: CanFrame,
    done: Instant,
}

struct Inner {
    cfg: InProcConfig,
    ports: Vec<Port>,
    wire_free_at: Instant,
    in_flight: Option<InFlight>,
    /// Every frame that completed on the wire, if recording was turned on (tests read it).
    log: Option<Vec<(PortId, CanFrame)>>,
    /// candump log sink ([`InProcBus::log_to`]).
    sink: Option<LogSink>,
}

struct LogSink {
    iface: &'static str,
    out: Box<dyn Write + Send>,
    /// The first write error (later frames are not written).
    failed: Option<std::io::ErrorKind>,
}

impl LogSink {
    fn write(&mut self, f: &CanFrame) {
        if self.failed.is_none() {
            if let Err(e) = crate::can::write_candump_line(&mut self.out, self.iface, f) {
                self.failed = Some(e.kind());
            }
        }
    }
    fn flush(&mut self) -> Result<(), std::io::ErrorKind> {
        if let Some(k) = self.failed {
            return Err(k);
        }
        self.out.flush().map_err(|e| e.kind())
    }
}

struct Shared {
    inner: Mutex<Inner>,
    delivered: Condvar,
    clock: Box<dyn Clock + Send + Sync>,
}

/// The wire. Cheap to clone: clones share the bus.
#[derive(Clone)]
pub struct InProcBus {
    shared: Arc<Shared>,
}

/// Nominal bits of a classic standard-id frame (SOF..IFS, without stuff bits).
fn frame_bits(f: &CanFrame) -> u64 {
    let data = if f.is_remote() { 0 } else { f.dlc() as u64 };
    47 + 8 * data
}

impl InProcBus {
    pub fn new(cfg: InProcConfig, clock: impl Clock + Send + Sync + 'static) -> Self {
        InProcBus {
            shared: Arc::new(Shared {
                inner: Mutex::new(Inner {
                    cfg,
                    ports: Vec::new(),
                    wire_free_at: Instant::ZERO,
                    in_flight: None,
                    log: None,
                    sink: None,
                }),
                delivered: Condvar::new(),
                clock: Box::new(clock),
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock (a failing test) must not cascade into every other
        // user of the bus: the state is still consistent between operations.
        self.shared
            .inner
            .lock()
            .unwrap_or_else(|poison| poison.into_inner())
    }

    /// The bus clock's time.
    pub fn now(&self) -> Instant {
        self.shared.clock.now()
    }

    /// Attaches a node with the default receive queue length.
    pub fn attach(&self, name: &'static str) -> InProcPort {
        let cap = self.lock().cfg.rx_queue_len;
        self.attach_with_rx_len(name, cap)
    }

    /// Attaches a node whose receive queue holds `rx_len` frames (a bus monitor wants a big one).
    pub fn attach_with_rx_len(&self, name: &'static str, rx_len: usize) -> InProcPort {
        let mut g = self.lock();
        let port = Port {
            name,
            attached: true,
            rx_cap: rx_len,
            tx: VecDeque::with_capacity(g.cfg.tx_queue_len),
            rx: VecDeque::with_capacity(rx_len.min(4096)),
            state: BusState::ErrorActive,
            stats: BusStats::default(),
            fail_next_send: None,
        };
        g.ports.push(port);
        InProcPort {
            bus: self.clone(),
            idx: g.ports.len() - 1,
        }
    }

    /// Starts recording every frame that completes on the wire (with its sender).
    pub fn record(&self) {
        let mut g = self.lock();
        if g.log.is_none() {
            g.log = Some(Vec::new());
        }
    }

    /// Writes every frame that completes on the wire from now on to `out`, one candump log line
    /// each (see [`crate::can::write_candump_line`]), naming the interface `iface`. Give a
    /// buffered writer: lines are written from the sending or receiving thread as frames
    /// complete. Flushed by [`InProcBus::flush_log`] and when the last bus handle is dropped,
    /// after the wire has run until every queued frame is out.
    pub fn log_to(&self, iface: &'static str, out: Box<dyn Write + Send>) {
        self.lock().sink = Some(LogSink {
            iface,
            out,
            failed: None,
        });
    }

    /// Flushes the candump log. Reports the first write or flush error, if any.
    pub fn flush_log(&self) -> Result<(), std::io::ErrorKind> {
        match self.lock().sink.as_mut() {
            Some(s) => s.flush(),
            None => Ok(()),
        }
    }

    /// Returns and clears the recorded frames (after delivering what is due by now).
    pub fn take_log(&self) -> Vec<(PortId, CanFrame)> {
        let now = self.now();
        let mut g = self.lock();
        pump(&mut g, now);
        g.log.as_mut().map(core::mem::take).unwrap_or_default()
    }

    /// [`Self::take_log`] without giving the buffer away: calls `f` with each recorded
    /// frame's sender and the frame, then clears the log keeping its capacity, so a caller
    /// draining it every control step allocates nothing once the log has grown to a step's
    /// frames. `f` runs with the bus locked: it must not use the bus.
    pub fn drain_log(&self, mut f: impl FnMut(&'static str, &CanFrame)) {
        let now = self.now();
        let mut g = self.lock();
        if pump(&mut g, now) {
            self.shared.delivered.notify_all();
        }
        let Inner { ports, log, .. } = &mut *g;
        if let Some(log) = log.as_mut() {
            for (port, frame) in log.iter() {
                f(ports[port.0].name, frame);
            }
            log.clear();
        }
    }

    /// Runs the wire until every queued frame is out (as if the clock ran on with nobody
    /// sending more), timestamping each when it would complete. What happens at the end of the
    /// process; also lets a test see frames a closed port left queued.
    pub fn drain_wire(&self) {
        let mut g = self.lock();
        if pump(&mut g, Instant(u64::MAX)) {
            self.shared.delivered.notify_all();
        }
    }

    /// Delivers every frame whose end of frame is at or before the bus clock's now.
    pub fn pump(&self) {
        let now = self.now();
        let mut g = self.lock();
        if pump(&mut g, now) {
            self.shared.delivered.notify_all();
        }
    }

    /// Puts `port`'s controller bus-off (as after too many transmit errors).
    pub fn inject_bus_off(&self, port: PortId) {
        let now = self.now();
        let mut g = self.lock();
        pump(&mut g, now);
        let p = &mut g.ports[port.0];
        if p.state != BusState::BusOff {
            p.stats.bus_off_count += 1;
        }
        p.stats.error_frames += 1;
        p.state = BusState::BusOff;
    }

    /// Restarts `port`'s controller after bus-off (like `restart-ms` expiring).
    pub fn restart(&self, port: PortId) {
        let now = self.now();
        let mut g = self.lock();
        pump(&mut g, now);
        let p = &mut g.ports[port.0];
        p.restart(now);
        p.stats.error_frames += 1;
    }

    /// Makes `port`'s next send fail with OS error `code` (e.g. `EIO` from a failing USB
    /// adapter); the frame is not queued. Later sends work again.
    pub fn fail_next_send(&self, port: PortId, code: i32) {
        self.lock().ports[port.0].fail_next_send = Some(code);
    }

    /// Sets a port's error state directly (error-warning / error-passive injection).
    pub fn set_state(&self, port: PortId, state: BusState) {
        let mut g = self.lock();
        g.ports[port.0].state = state;
        g.ports[port.0].stats.error_frames += 1;
    }

    pub fn stats(&self, port: PortId) -> BusStats {
        self.lock().ports[port.0].stats
    }

    pub fn port_name(&self, port: PortId) -> &'static str {
        self.lock().ports[port.0].name
    }

    /// Frames `port` has queued that have not started on the wire.
    pub fn pending_tx(&self, port: PortId) -> usize {
        self.lock().ports[port.0].tx.len()
    }
}

/// Moves frames onto and off the wire up to `now`. Returns whether anything was delivered.
fn pump(g: &mut Inner, now: Instant) -> bool {
    let mut delivered = false;
    loop {
        if g.in_flight.is_none() {
            // Arbitration: among frames waiting when the wire frees up, the lowest id wins.
            // A detached (closed) port's queued frames still go out, as from a kernel queue.
            let earliest = g
                .ports
                .iter()
                .filter(|p| p.state != BusState::BusOff)
                .filter_map(|p| p.tx.front().map(|(t, _)| *t))
                .min();
            let Some(earliest) = earliest else { break };
            let start = earliest.max(g.wire_free_at);
            if start > now {
                break;
            }
            let winner = g
                .ports
                .iter()
                .enumerate()
                .filter(|(_, p)| p.state != BusState::BusOff)
                .filter_map(|(i, p)| {
                    p.tx.front()
                        .filter(|(t, _)| *t <= start)
                        .map(|(_, f)| (f.id(), i))
                })
                .min();
            let Some((_, idx)) = winner else { break };
            let (_, frame) = g.ports[idx]
                .tx
                .pop_front()
                .expect("winner has a head frame");
            let ns = frame_bits(&frame) * 1_000_000_000 / g.cfg.bitrate.max(1) as u64;
            g.in_flight = Some(InFlight {
                port: idx,
                frame,
                done: start + Duration::from_nanos(ns),
            });
        }
        let fl = g.in_flight.as_ref().expect("set above");
        if fl.done > now {
            break;
        }
        let InFlight { port, frame, done } = g.in_flight.take().expect("checked");
        let frame = frame.with_timestamp(done);
        g.wire_free_at = done;
        for (i, p) in g.ports.iter_mut().enumerate() {
            if i == port || !p.attached || p.state == BusState::BusOff {
                continue;
            }
            if p.rx.len() >= p.rx_cap {
                p.stats.rx_dropped += 1;
            } else {
                p.rx.push_back(frame);
            }
        }
        if let Some(log) = g.log.as_mut() {
            log.push((PortId(port), frame));
        }
        if let Some(sink) = g.sink.as_mut() {
            sink.write(&frame);
        }
        delivered = true;
    }
    delivered
}

impl Drop for Shared {
    /// The last handle is gone: run the wire until every queued frame (including those of
    /// closed ports, e.g. a drop guard's stop) is out, then flush the log. Never panics: this
    /// also runs while unwinding.
    fn drop(&mut self) {
        let g = self
            .inner
            .get_mut()
            .unwrap_or_else(|poison| poison.into_inner());
        pump(g, Instant(u64::MAX));
        if let Some(s) = g.sink.as_mut() {
            let _ = s.flush();
        }
    }
}

/// One node's connection to an [`InProcBus`]. Detaches on drop; what it already queued still
/// goes out.
pub struct InProcPort {
    bus: InProcBus,
    idx: usize,
}

impl InProcPort {
    pub fn id(&self) -> PortId {
        PortId(self.idx)
    }
    pub fn bus(&self) -> &InProcBus {
        &self.bus
    }
    pub fn now(&self) -> Instant {
        self.bus.now()
    }
}

impl Drop for InProcPort {
    fn drop(&mut self) {
        let mut g = self.bus.lock();
        let p = &mut g.ports[self.idx];
        p.attached = false;
        p.rx.clear();
    }
}

impl CanBus for InProcPort {
    fn try_send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        let now = self.bus.now();
        let mut g = self.bus.lock();
        pump(&mut g, now);
        let cap = g.cfg.tx_queue_len;
        let p = &mut g.ports[self.idx];
        if !p.attached {
            return Err(CanError::Down);
        }
        if p.state == BusState::BusOff {
            return Err(CanError::BusOff);
        }
        if let Some(code) = p.fail_next_send.take() {
            return Err(CanError::Io { op: "send", code });
        }
        if p.tx.len() >= cap {
            p.stats.tx_would_block += 1;
            return Err(CanError::WouldBlock);
        }
        p.tx.push_back((now, *frame));
        p.stats.tx_frames += 1;
        Ok(())
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, CanError> {
        let shared = &self.bus.shared;
        let deadline = std::time::Instant::now() + timeout;
        let mut g = self.bus.lock();
        loop {
            let now = shared.clock.now();
            if pump(&mut g, now) {
                shared.delivered.notify_all();
            }
            let p = &mut g.ports[self.idx];
            if !p.attached {
                return Err(CanError::Down);
            }
            if p.state == BusState::BusOff {
                return Err(CanError::BusOff);
            }
            if let Some(f) = p.rx.pop_front() {
                p.stats.rx_frames += 1;
                return Ok(Some(f));
            }
            // Waiting only makes sense when another thread sends or a real clock moves frames
            // off the wire; with a simulated clock callers poll with a zero timeout.
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let wait = left.min(Duration::from_millis(1));
            g = shared
                .delivered
                .wait_timeout(g, wait)
                .unwrap_or_else(|poison| poison.into_inner())
                .0;
        }
    }

    fn state(&self) -> BusState {
        self.bus.lock().ports[self.idx].state
    }

    fn stats(&self) -> BusStats {
        self.bus.lock().ports[self.idx].stats
    }

    fn discard_pending_tx(&mut self) -> usize {
        let mut g = self.bus.lock();
        if g.cfg.kernel_tx_queue {
            return 0;
        }
        let p = &mut g.ports[self.idx];
        let n = p.tx.len();
        p.tx.clear();
        p.stats.tx_discarded += n as u64;
        n
    }

    /// Link down and up: the queue is dropped and the controller restarts error-active. A
    /// frame already on the wire completes (nothing recalls it).
    fn flush_link(&mut self) -> Result<usize, CanError> {
        let now = self.bus.now();
        let mut g = self.bus.lock();
        pump(&mut g, now);
        if !g.cfg.link_flush_permitted {
            return Err(CanError::FlushRefused {
                why: "link down/up not permitted (CAP_NET_ADMIN)",
            });
        }
        let p = &mut g.ports[self.idx];
        if !p.attached {
            return Err(CanError::Down);
        }
        let n = p.tx.len();
        p.tx.clear();
        p.stats.tx_discarded += n as u64;
        p.restart(now);
        p.stats.link_flushes += 1;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::clock::SimClock;

    fn bus(cfg: InProcConfig) -> (SimClock, InProcBus) {
        let clock = SimClock::new();
        (clock.clone(), InProcBus::new(cfg, clock))
    }

    #[test]
    fn frames_arrive_only_after_their_wire_time_with_timestamps() {
        let (clock, bus) = bus(InProcConfig::default());
        let mut a = bus.attach("a");
        let mut b = bus.attach("b");
        let mut c = bus.attach("c");
        a.try_send(&CanFrame::new(0x10, &[1; 8]).unwrap()).unwrap();
        // 111 bits at 500 kbit/s = 222 us on the wire.
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap(), None);
        clock.advance(Duration::from_micros(221));
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap(), None);
        clock.advance(Duration::from_micros(1));
        let got = b.recv_timeout(Duration::ZERO).unwrap().expect("delivered");
        assert_eq!(got.timestamp(), Instant(222_000));
        assert_eq!(got.data(), &[1; 8]);
        assert!(
            c.recv_timeout(Duration::ZERO).unwrap().is_some(),
            "every node sees it"
        );
        assert_eq!(
            a.recv_timeout(Duration::ZERO).unwrap(),
            None,
            "no echo to the sender"
        );
    }

    #[test]
    fn full_tx_queue_would_block_and_counts() {
        let (_clock, bus) = bus(InProcConfig {
            tx_queue_len: 3,
            ..Default::default()
        });
        let mut a = bus.attach("a");
        let _b = bus.attach("b");
        let f = CanFrame::new(1, &[]).unwrap();
        for _ in 0..3 {
            a.try_send(&f).unwrap();
        }
        // The first frame went onto the wire at once, so one more fits.
        a.try_send(&f).unwrap();
        assert_eq!(a.try_send(&f), Err(CanError::WouldBlock));
        assert_eq!(a.stats().tx_would_block, 1);
        assert_eq!(a.discard_pending_tx(), 3);
        assert_eq!(a.stats().tx_discarded, 3);
    }

    #[test]
    fn rx_overflow_drops_and_counts() {
        let (clock, bus) = bus(InProcConfig::default());
        let mut a = bus.attach("a");
        let mut b = bus.attach_with_rx_len("b", 2);
        for i in 0..4 {
            a.try_send(&CanFrame::new(i, &[]).unwrap()).unwrap();
        }
        clock.advance(Duration::from_millis(5));
        bus.pump();
        assert_eq!(b.stats().rx_dropped, 2);
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap().unwrap().id(), 0);
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap().unwrap().id(), 1);
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap(), None);
    }

    #[test]
    fn arbitration_lowest_id_first() {
        let (clock, bus) = bus(InProcConfig::default());
        let mut a = bus.attach("a");
        let mut b = bus.attach("b");
        let mut m = bus.attach("monitor");
        a.try_send(&CanFrame::new(0x300, &[]).unwrap()).unwrap(); // takes the idle wire
        a.try_send(&CanFrame::new(0x200, &[]).unwrap()).unwrap();
        b.try_send(&CanFrame::new(0x100, &[]).unwrap()).unwrap();
        clock.advance(Duration::from_millis(1));
        let ids: Vec<u16> = std::iter::from_fn(|| m.recv_timeout(Duration::ZERO).unwrap())
            .map(|f| f.id())
            .collect();
        assert_eq!(ids, vec![0x300, 0x100, 0x200]);
    }

    #[test]
    fn bus_off_refuses_traffic_and_keeps_queued_frames_until_restart() {
        let (clock, bus) = bus(InProcConfig::default());
        let mut a = bus.attach("a");
        let mut b = bus.attach("b");
        a.try_send(&CanFrame::new(7, &[]).unwrap()).unwrap();
        a.try_send(&CanFrame::new(8, &[]).unwrap()).unwrap();
        bus.inject_bus_off(a.id());
        assert_eq!(a.state(), BusState::BusOff);
        assert_eq!(
            a.try_send(&CanFrame::new(9, &[]).unwrap()),
            Err(CanError::BusOff)
        );
        assert_eq!(a.recv_timeout(Duration::ZERO), Err(CanError::BusOff));
        clock.advance(Duration::from_millis(1));
        // Frame 7 was already on the wire; 8 waits in a's queue while a is bus-off.
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap().unwrap().id(), 7);
        assert_eq!(b.recv_timeout(Duration::ZERO).unwrap(), None);
        bus.restart(a.id());
        clock.advance(Duration::from_millis(1));
        assert_eq!(
            b.recv_timeout(Duration::ZERO).unwrap().unwrap().id(),
            8,
            "stale frame goes out after restart: the pitfall the drive code must handle"
        );
        let s = a.stats();
        assert_eq!((s.bus_off_count, s.restart_count), (1, 1));
    }

    #[test]
    fn a_kernel_queue_survives_discard_and_bus_off_and_only_a_link_flush_empties_it() {
        let (clock, bus) = bus(InProcConfig {
            kernel_tx_queue: true,
            ..Default::default()
        });
        let mut a = bus.attach("a");
        let mut b = bus.attach("b");
        for id in [7, 8, 9] {
            a.try_send(&CanFrame::new(id, &[]).unwrap()).unwrap();
        }
        bus.inject_bus_off(a.id());
        assert_eq!(
            a.discard_pending_tx(),
            0,
            "SocketCAN cannot reach the qdisc"
        );
        bus.restart(a.id());
        clock.advance(Duration::from_millis(1));
        let ids: Vec<u16> = std::iter::from_fn(|| b.recv_timeout(Duration::ZERO).unwrap())
            .map(|f| f.id())
            .collect();
        assert_eq!(ids, vec![7, 8, 9], "stale frames go out after the restart");

        for id in [10, 11, 12] {
            a.try_send(&CanFrame::new(id, &[]).unwrap()).unwrap();
        }
        bus.inject_bus_off(a.id());
        // 10 was on the wire already; 11 and 12 wait below the socket.
        assert_eq!(a.flush_link(), Ok(2));
        assert_eq!(a.state(), BusState::ErrorActive, "the flush restarts it");
        a.try_send(&CanFrame::new(13, &[]).unwrap()).unwrap();
        clock.advance(Duration::from_millis(1));
        let ids: Vec<u16> = std::iter::from_fn(|| b.recv_timeout(Duration::ZERO).unwrap())
            .map(|f| f.id())
            .collect();
        assert_eq!(ids, vec![10, 13]);
        let s = a.stats();
        assert_eq!((s.link_flushes, s.restart_count, s.tx_discarded), (1, 2, 2));
    }

    #[test]
    fn a_link_flush_without_permission_is_refused_and_changes_nothing() {
        let (_clock, bus) = bus(InProcConfig {
            kernel_tx_queue: true,
            link_flush_permitted: false,
            ..Default::default()
        });
        let mut a = bus.attach("a");
        let _b = bus.attach("b");
        a.try_send(&CanFrame::new(1, &[]).unwrap()).unwrap();
        a.try_send(&CanFrame::new(2, &[]).unwrap()).unwrap();
        bus.inject_bus_off(a.id());
        assert!(matches!(a.flush_link(), Err(CanError::FlushRefused { .. })));
        assert_eq!(a.state(), BusState::BusOff);
        assert_eq!(bus.pending_tx(a.id()), 1);
    }

    #[test]
    fn closed_port_still_sends_what_it_queued_and_the_log_is_flushed_at_the_end() {
        #[derive(Clone, Default)]
        struct Buf(Arc<Mutex<Vec<u8>>>);
        impl Write for Buf {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                self.0.lock().unwrap().extend_from_slice(b);
                Ok(b.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let (clock, bus) = bus(InProcConfig::default());
        let out = Buf::default();
        bus.log_to("can0", Box::new(std::io::BufWriter::new(out.clone())));
        let mut a = bus.attach("a");
        let mut m = bus.attach("monitor");
        clock.advance(Duration::from_millis(1));
        a.try_send(&CanFrame::new(0x0D, &[1, 2]).unwrap()).unwrap();
        a.try_send(&CanFrame::new(0x2D, &[3]).unwrap()).unwrap();
        drop(a);
        // The first frame took the idle wire at 1 ms; both complete while the clock runs.
        clock.advance(Duration::from_millis(1));
        let got: Vec<u16> = std::iter::from_fn(|| m.recv_timeout(Duration::ZERO).unwrap())
            .map(|f| f.id())
            .collect();
        assert_eq!(
            got,
            vec![0x0D, 0x2D],
            "a closed port's queue is not recalled"
        );
        // Queued, then everything is dropped before the clock moves: still on the wire.
        let mut b = bus.attach("b");
        b.try_send(&CanFrame::new(0x01, &[]).unwrap()).unwrap();
        assert!(out.0.lock().unwrap().is_empty(), "buffered until flushed");
        drop((b, m, bus));
        let text = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
        // 0x0D: 63 bits = 126 us from 1 ms; 0x2D: 55 bits = 110 us; 0x01 at 2 ms: 47 bits.
        assert_eq!(
            text,
            "(0.001126) can0 00D#0102\n(0.001236) can0 02D#03\n(0.002094) can0 001#\n"
        );
    }

    #[test]
    fn dropped_port_is_detached() {
        let (clock, bus) = bus(InProcConfig::default());
        let mut a = bus.attach("a");
        let b = bus.attach("b");
        let id = b.id();
        drop(b);
        a.try_send(&CanFrame::new(1, &[]).unwrap()).unwrap();
        clock.advance(Duration::from_millis(1));
        bus.pump();
        assert_eq!(bus.stats(id).rx_frames, 0);
        assert_eq!(bus.port_name(id), "b");
    }
}
