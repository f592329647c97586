//! `kprl-bench`: latency figures of the real loop and of the ONNX files (issue 8).
//!
//! ```text
//! kprl-bench loop --steps 1000            # the real loop on the sim, via CAN: p50..max per stage
//! kprl-bench loop --live --steps 1000     # the same without/with --live, with/without a client
//! kprl-bench onnx FILE.. --write DIR      # raw tract inference time, inputs/outputs for ORT
//! kprl-bench profile FILE                 # tract time per node and per op kind
//! kprl-bench match --keypoints 256        # the matcher at K x K x 64
//! kprl-bench peak                         # one core's f32 FMA peak (the share-of-peak base)
//! ```
//! `scripts/bench_vs_ort.py` drives `onnx` and runs the same files and inputs in onnxruntime.
//! All timings are single-threaded (tract runs on the calling thread).

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result};
use clap::{Parser, Subcommand};
use kprl::bench::{quantile, RawModel, SimBench};
use runtime::config::Config;
use runtime::hal::DriveBase as _;
use runtime::stats::{fmt_ns, LoopStats, Stage};
use serde_json::json;

#[derive(Parser)]
#[command(
    name = "kprl-bench",
    version,
    about = "Latency benchmarks of the kprl loop and models"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Runs N steps of the real control loop on the simulator and prints p50/p99/p99.9/max
    /// per stage and the deadline jitter (table, and JSON with --json).
    Loop {
        /// Measured steps (after --warmup steps that are not counted).
        #[arg(long, default_value_t = 1000)]
        steps: u32,
        #[arg(long, default_value_t = 20)]
        warmup: u32,
        /// Robot configuration (TOML); default: built-in defaults.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Extractor (as models.extractor): xfeat, xfeat-int8, builtin:patch or a path.
        #[arg(long)]
        extractor: Option<String>,
        /// Policy (as models.policy): keypointrl, keypointrl-int8, builtin:servo or a path.
        #[arg(long)]
        policy: Option<String>,
        /// Build (if needed) and use the generated XFeat files at this size, e.g. 256x256.
        #[arg(long, value_name = "WxH")]
        size: Option<String>,
        /// Latency budget L in ms (overrides control.latency_ms).
        #[arg(long)]
        latency_ms: Option<f64>,
        /// Drive the simulator directly instead of through the CAN stack (ODrive over the
        /// in-process bus, the default: the command stage then ends with frames on the bus).
        #[arg(long)]
        direct: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also write the figures as JSON to this file ("-" for stdout).
        #[arg(long)]
        json: Option<PathBuf>,
        /// Run the loop thread SCHED_FIFO at this priority (as kprl-run --rt-priority): on a
        /// shared machine the figures then show the loop's own cost, not other processes'.
        #[arg(long, value_name = "1..99")]
        rt_priority: Option<i64>,
        /// Pin the loop thread to this CPU.
        #[arg(long)]
        cpu: Option<i64>,
        /// Compare the loop's work and overruns in three phases of --steps each, in one
        /// run: no live server; `--live` with no client; `--live` with a client subscribed
        /// to every channel (scripts/live_client.py: python3 + websockets).
        #[arg(long)]
        live: bool,
    },
    /// Times raw tract inference of ONNX files on fixed inputs (no pre/post-processing).
    Onnx {
        files: Vec<PathBuf>,
        #[arg(long, default_value_t = 300)]
        iters: usize,
        #[arg(long, default_value_t = 30)]
        warmup: usize,
        /// Write each file's inputs and tract outputs as raw little-endian f32 to
        /// DIR/<file stem>/<name>.bin (for scripts/bench_vs_ort.py).
        #[arg(long)]
        write: Option<PathBuf>,
        /// Print one JSON line per file instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Splits `OnnxExtractor::extract` (thread CPU time, median): the whole call, the graph
    /// alone on the same input, and post-processing alone.
    Extract {
        file: PathBuf,
        #[arg(long, default_value_t = 200)]
        iters: usize,
    },
    /// Times `match_features` (mutual NN, cosine >= 0.82, the 8-d rows) on two sets of K
    /// random unit 64-d descriptors, half of the goal's noisy copies of the observation's:
    /// thread CPU time, p50 and p99.
    Match {
        #[arg(long, default_value_t = runtime::features::DEFAULT_KEYPOINTS)]
        keypoints: usize,
        /// The rule: "cosine" (>= 0.82, the default) or "ratio" (0.8).
        #[arg(long, default_value = "cosine")]
        rule: String,
        #[arg(long, default_value_t = 2000)]
        iters: usize,
        /// Print one JSON line instead of text.
        #[arg(long)]
        json: bool,
    },
    /// One thread's f32 peak: an FMA loop of 12 independent chains (enough to fill both FMA
    /// pipes at FMA latency 4) in AVX2 and, where the CPU has it, AVX-512F; the best GFLOP/s
    /// of --reps runs of thread CPU time, of the wider one.
    /// The base of the share-of-peak figures in `scripts/bench_vs_ort.py`.
    Peak {
        #[arg(long, default_value_t = 15)]
        reps: usize,
        /// Print one JSON line instead of text.
        #[arg(long)]
        json: bool,
    },
    /// tract time per node (median over --iters runs) and per op kind.
    Profile {
        file: PathBuf,
        #[arg(long, default_value_t = 100)]
        iters: usize,
        /// Show this many of the slowest nodes.
        #[arg(long, default_value_t = 25)]
        top: usize,
    },
}

fn main() {
    if let Err(e) = try_main() {
        eprintln!("kprl-bench: {e:#}");
        std::process::exit(2);
    }
}

fn try_main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Loop {
            steps,
            warmup,
            config,
            extractor,
            policy,
            size,
            latency_ms,
            direct,
            seed,
            json,
            rt_priority,
            cpu,
            live,
        } => {
            let req = kprl::rt::RtRequest {
                priority: rt_priority,
                cpu,
                mlock: false,
            };
            let mut rt_notes = Vec::new();
            if !req.is_empty() {
                for r in req.apply()? {
                    eprintln!("kprl-bench: {r}");
                    rt_notes.push(r.to_string());
                }
            }
            let mut cfg = match &config {
                Some(p) => {
                    Config::from_file(p).with_context(|| format!("loading {}", p.display()))?
                }
                None => Config::default(),
            };
            if let Some(s) = &size {
                let (w, h) = parse_size(s)?;
                let (f, q) = kprl::bench::ensure_xfeat_sized(w, h)?;
                let name = extractor.as_deref().unwrap_or(&cfg.models.extractor);
                cfg.models.extractor = match name {
                    "xfeat" => f.display().to_string(),
                    "xfeat-int8" => q.display().to_string(),
                    other => {
                        anyhow::bail!("--size needs --extractor xfeat or xfeat-int8, not {other:?}")
                    }
                };
                cfg.models.input_width = w as i64;
                cfg.models.input_height = h as i64;
            } else if let Some(e) = extractor {
                cfg.models.extractor = e;
            }
            if let Some(p) = policy {
                cfg.models.policy = p;
            }
            if let Some(l) = latency_ms {
                cfg.control.latency_ms = l;
            }
            anyhow::ensure!(
                cfg.control.spin_us > 0,
                "control.spin_us must be > 0 for kprl-bench (it tells deadline waits from motion polls)"
            );
            if live {
                return live_compare(&cfg, steps, warmup, !direct, seed, json.as_deref());
            }
            run_loop(
                &cfg,
                steps,
                warmup,
                !direct,
                seed,
                json.as_deref(),
                &rt_notes,
            )
        }
        Cmd::Onnx {
            files,
            iters,
            warmup,
            write,
            json,
        } => {
            for f in &files {
                onnx_one(f, iters, warmup, write.as_deref(), json)?;
            }
            Ok(())
        }
        Cmd::Profile { file, iters, top } => profile(&file, iters, top),
        Cmd::Match {
            keypoints,
            rule,
            iters,
            json,
        } => match_bench(keypoints, &rule, iters, json),
        Cmd::Peak { reps, json } => peak(reps, json),
        Cmd::Extract { file, iters } => extract_split(&file, iters),
    }
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("--size {s:?}: expected WxH, e.g. 256x256"))?;
    Ok((w.parse()?, h.parse()?))
}

/// CPU model, core count and load average: every figure is quoted with the machine.
fn machine() -> serde_json::Value {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    let load = std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default();
    json!({ "cpu": cpu, "cores": cores, "loadavg": load })
}

fn run_loop(
    cfg: &Config,
    steps: u32,
    warmup: u32,
    via_can: bool,
    seed: u64,
    json_out: Option<&Path>,
    rt_notes: &[String],
) -> Result<()> {
    let ModelBench {
        cfg,
        bench: mut b,
        ext,
        pol,
        size: (w, h),
    } = bench_on_models(cfg, via_can, seed)?;
    let cfg = &cfg;
    let max_steps = cfg.control.max_steps.max(1) as u32;
    let load0 = machine();
    eprintln!(
        "kprl-bench: {warmup} + {steps} steps, {ext} + {pol} at {w}x{h}, L = {} ms, {}",
        cfg.control.latency_ms,
        if via_can {
            "ODrive over the in-process CAN bus"
        } else {
            "direct sim base"
        }
    );
    let mut arrival = runtime::control::NeverArrive;
    let mut in_episode = 0u32;
    for i in 0..warmup + steps {
        if i == warmup {
            b.lp.stats = LoopStats::new();
        }
        if in_episode == max_steps || b.sim.episode_done() {
            b.next_episode()?;
            in_episode = 0;
        }
        b.lp.step(in_episode, &mut arrival)
            .map_err(|e| anyhow::anyhow!("step {i}: {e}"))?;
        in_episode += 1;
    }
    b.lp.base.inner.stop().ok();
    let s = &b.lp.stats;
    println!(
        "kprl-bench loop: {ext} + {pol}, {w}x{h}, {steps} steps, L = {} ms, {}",
        cfg.control.latency_ms,
        if via_can { "via CAN" } else { "direct" }
    );
    print!("{}", s.table());
    println!(
        "overruns {} (skipped {}), commands {}, late issues (> 100 us) {}",
        s.overruns, s.skipped, s.commands, s.late_issues
    );
    if let Some(p) = json_out {
        let stages: serde_json::Map<String, serde_json::Value> = Stage::ALL
            .iter()
            .map(|st| (st.name().to_string(), json!(s.stage(*st))))
            .collect();
        let v = json!({
            "extractor": ext, "policy": pol, "width": w, "height": h,
            "steps": steps, "latency_ms": cfg.control.latency_ms, "via_can": via_can,
            "stages": stages, "deadline_jitter": s.jitter(),
            "overruns": s.overruns, "skipped": s.skipped, "commands": s.commands,
            "late_issues": s.late_issues, "machine_before": load0, "machine_after": machine(),
            "rt": rt_notes,
        });
        let text = serde_json::to_string_pretty(&v)?;
        if p == Path::new("-") {
            println!("{text}");
        } else {
            std::fs::write(p, text + "\n").with_context(|| format!("writing {}", p.display()))?;
        }
    }
    Ok(())
}

/// One phase of [`live_compare`]: `warmup + steps` steps, each handed to `feed` if any.
#[cfg(feature = "live")]
fn live_phase(
    phase: &str,
    b: &mut SimBench<kprl::bench::BenchClock>,
    steps: u32,
    warmup: u32,
    mut feed: Option<&mut recorder::Recorder>,
) -> Result<LoopStats> {
    use runtime::control::StepView;
    let max_steps = b.lp.cfg.max_steps.max(1);
    let mut arrival = runtime::control::NeverArrive;
    b.next_episode()?;
    let mut in_episode = 0u32;
    for i in 0..warmup + steps {
        if i == warmup {
            b.lp.stats = LoopStats::new();
        }
        if in_episode == max_steps || b.sim.episode_done() {
            b.next_episode()?;
            in_episode = 0;
        }
        let (outcome, motion) =
            b.lp.step(in_episode, &mut arrival)
                .map_err(|e| anyhow::anyhow!("{phase}: step {i}: {e}"))?;
        if let Some(rec) = feed.as_deref_mut() {
            let status = b.lp.base.status();
            let lp = &b.lp;
            rec.record_step(
                &StepView {
                    record: lp.last_step(),
                    outcome,
                    motion: &motion,
                    status,
                    frame: lp.frame(),
                    observation: lp.observation(),
                    goal: lp.goal_features(),
                    matches: lp.matches(),
                },
                None,
                |_| {},
            );
        }
        in_episode += 1;
    }
    b.lp.base.inner.stop().ok();
    Ok(std::mem::replace(&mut b.lp.stats, LoopStats::new()))
}

/// `kprl-bench loop --live`: the loop in real time without the live server, with it and no
/// client, and with a client subscribed to every channel; work p99 and overruns side by side.
#[cfg(feature = "live")]
fn live_compare(
    cfg: &Config,
    steps: u32,
    warmup: u32,
    via_can: bool,
    seed: u64,
    json_out: Option<&Path>,
) -> Result<()> {
    let ModelBench {
        cfg,
        bench: mut b,
        ext,
        pol,
        size: (w, h),
    } = bench_on_models(cfg, via_can, seed)?;
    let cfg = &cfg;
    let load0 = machine();
    eprintln!(
        "kprl-bench: 3 phases of {warmup} + {steps} steps, {ext} + {pol} at {w}x{h}, L = {} ms",
        cfg.control.latency_ms
    );
    let mut rows = Vec::new();
    // 1. No live server.
    let s = live_phase("no --live", &mut b, steps, warmup, None)?;
    rows.push(("no --live".to_string(), s, None));
    // 2 and 3: one server; a client joins for the third phase.
    let (mut rec, server) = kprl::live::open_live(
        "127.0.0.1:0".parse().unwrap(),
        w,
        h,
        false,
        kprl::record::CanRecording::None,
        runtime::hal::Clock::now(&b.lp.clock).0,
    )?;
    let s = live_phase("--live, no client", &mut b, steps, warmup, Some(&mut rec))?;
    let published0 = (rec.sent(), rec.dropped());
    rows.push(("--live, no client".to_string(), s, Some(published0)));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/live_client.py");
    let mut client = std::process::Command::new("python3")
        .arg(&script)
        .arg(server.url())
        .args([
            "/camera/image",
            "/camera/annotations",
            "/goal/image",
            "/goal/annotations",
        ])
        .args([
            "/policy",
            "/latency",
            "/base/command",
            "/base/feedback",
            "/episode",
        ])
        .args(["--min", "1000000000", "--timeout", "3600"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", script.display()))?;
    anyhow::ensure!(
        server.wait_for_subscriptions(5, std::time::Duration::from_secs(30)),
        "the client ({}) did not subscribe within 30 s; is `websockets` installed \
         (python3 -m pip install websockets)?",
        script.display()
    );
    let s = live_phase("--live, 1 client", &mut b, steps, warmup, Some(&mut rec))?;
    let (sent, dropped) = (rec.sent(), rec.dropped());
    rows.push((
        "--live, 1 client".to_string(),
        s,
        Some((sent - published0.0, dropped - published0.1)),
    ));
    let report = rec.finish()?;
    let _ = client.kill();
    let out = client.wait_with_output()?;
    let client_line = String::from_utf8_lossy(&out.stdout).trim().to_string();
    println!(
        "kprl-bench loop --live: {ext} + {pol}, {w}x{h}, {steps} steps per phase, L = {} ms, {}",
        cfg.control.latency_ms,
        if via_can { "via CAN" } else { "direct" }
    );
    println!(
        "{:<20} {:>10} {:>10} {:>10} {:>9} {:>12} {:>9}",
        "phase", "work p50", "work p99", "work max", "overruns", "live queued", "dropped"
    );
    let mut json_rows = Vec::new();
    for (name, s, live) in &rows {
        let wk = s.stage(Stage::Work);
        let (q, d) = live.map_or(("-".into(), "-".into()), |(q, d)| {
            (q.to_string(), d.to_string())
        });
        println!(
            "{:<20} {:>10} {:>10} {:>10} {:>9} {:>12} {:>9}",
            name,
            fmt_ns(wk.p50_ns),
            fmt_ns(wk.p99_ns),
            fmt_ns(wk.max_ns),
            s.overruns,
            q,
            d
        );
        json_rows.push(json!({
            "phase": name, "work": wk, "overruns": s.overruns, "skipped": s.skipped,
            "deadline_jitter": s.jitter(),
            "live_queued": live.map(|l| l.0), "live_dropped": live.map(|l| l.1),
        }));
    }
    println!(
        "live server: {} steps published, {} messages; client: {}",
        report.steps_recorded,
        report.messages.values().sum::<u64>(),
        if client_line.is_empty() {
            "(no output)"
        } else {
            "connected and subscribed"
        }
    );
    if let Some(p) = json_out {
        let v = json!({
            "extractor": ext, "policy": pol, "width": w, "height": h, "steps": steps,
            "latency_ms": cfg.control.latency_ms, "via_can": via_can, "phases": json_rows,
            "live_messages": report.messages, "machine_before": load0, "machine_after": machine(),
        });
        let text = serde_json::to_string_pretty(&v)?;
        if p == Path::new("-") {
            println!("{text}");
        } else {
            std::fs::write(p, text + "\n").with_context(|| format!("writing {}", p.display()))?;
        }
    }
    Ok(())
}

#[cfg(not(feature = "live"))]
fn live_compare(_: &Config, _: u32, _: u32, _: bool, _: u64, _: Option<&Path>) -> Result<()> {
    anyhow::bail!("--live: this kprl-bench was built without the live feature")
}

fn write_f32(path: &Path, data: &[f32]) -> Result<()> {
    let mut f =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    f.write_all(&bytes)?;
    Ok(())
}

fn onnx_one(
    file: &Path,
    iters: usize,
    warmup: usize,
    write: Option<&Path>,
    json_out: bool,
) -> Result<()> {
    let mut m = RawModel::load(file)?;
    if let Some(dir) = write {
        let stem = file
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default();
        let d = dir.join(stem);
        std::fs::create_dir_all(&d)?;
        for (name, _, data) in &m.inputs {
            write_f32(&d.join(format!("{name}.bin")), data)?;
        }
        for (name, _, data) in m.run()? {
            write_f32(&d.join(format!("out_{name}.bin")), &data)?;
        }
    }
    let (t, cpu) = m.time(warmup, iters)?;
    let (p50, p99) = (quantile(&t, 0.5), quantile(&t, 0.99));
    let cpu50 = quantile(&cpu, 0.5);
    if json_out {
        let inputs: Vec<_> = m
            .inputs
            .iter()
            .map(|(n, s, _)| json!({"name": n, "shape": s}))
            .collect();
        println!(
            "{}",
            json!({"file": file.display().to_string(), "runtime": "tract", "iters": iters,
                   "p50_ns": p50, "p99_ns": p99, "min_ns": t[0], "cpu_p50_ns": cpu50,
                   "inputs": inputs})
        );
    } else {
        println!(
            "{}: tract, {iters} runs: median {}, p99 {}, min {}; thread CPU time median {}",
            file.display(),
            fmt_ns(p50),
            fmt_ns(p99),
            fmt_ns(t[0]),
            fmt_ns(cpu50)
        );
    }
    Ok(())
}

fn extract_split(file: &Path, iters: usize) -> Result<()> {
    use kprl::bench::thread_cpu_ns;
    use runtime::onnx_extractor::{OnnxExtractor, OnnxExtractorConfig};
    use runtime::perception::Extractor as _;
    let mut ex = OnnxExtractor::load(file, &OnnxExtractorConfig::default())?;
    let (w, h) = ex.input_size();
    let frame = kprl::bench::checker_frame(w, h);
    let mut out = runtime::features::Features::boxed(w, h, ex.desc_dim());
    let mut raw = RawModel::load(file)?;
    let med = |f: &mut dyn FnMut()| -> u64 {
        for _ in 0..20 {
            f();
        }
        let mut v: Vec<u64> = (0..iters)
            .map(|_| {
                let c0 = thread_cpu_ns();
                f();
                thread_cpu_ns() - c0
            })
            .collect();
        v.sort_unstable();
        quantile(&v, 0.5)
    };
    for round in 0..4 {
        let e = med(&mut || ex.extract(&frame, &mut out).unwrap());
        let g = med(&mut || drop(raw.state.run(raw.inputs_tvalues()).unwrap()));
        println!(
            "round {round}: extract() {} CPU, graph alone {} CPU (thread CPU time medians)",
            fmt_ns(e),
            fmt_ns(g)
        );
    }
    Ok(())
}

fn profile(file: &Path, iters: usize, top: usize) -> Result<()> {
    let mut m = RawModel::load(file)?;
    let nodes = m.profile(iters)?;
    let total: f64 = nodes.iter().map(|n| n.2).sum();
    println!(
        "{}: {} nodes, sum of per-node medians {}",
        file.display(),
        nodes.len(),
        fmt_ns(total as u64)
    );
    let mut by_op: Vec<(String, f64, usize)> = Vec::new();
    for (_, op, t) in &nodes {
        match by_op.iter_mut().find(|(o, _, _)| o == op) {
            Some(e) => {
                e.1 += t;
                e.2 += 1;
            }
            None => by_op.push((op.clone(), *t, 1)),
        }
    }
    by_op.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("{:<28} {:>6} {:>10} {:>6}", "op", "nodes", "time", "share");
    for (op, t, n) in &by_op {
        println!(
            "{op:<28} {n:>6} {:>10} {:>5.1}%",
            fmt_ns(*t as u64),
            100.0 * t / total
        );
    }
    let mut sorted = nodes.clone();
    sorted.sort_by(|a, b| b.2.total_cmp(&a.2));
    println!("\nslowest nodes:");
    for (name, op, t) in sorted.iter().take(top) {
        println!(
            "{:>10} {:>5.1}%  {op:<22} {name}",
            fmt_ns(*t as u64),
            100.0 * t / total
        );
    }
    Ok(())
}

fn match_bench(k: usize, rule: &str, iters: usize, json: bool) -> Result<()> {
    use runtime::features::{
        match_features, DescriptorCode, MatchRule, MatchSet, MAX_DESC_DIM, MAX_KEYPOINTS,
    };
    anyhow::ensure!(
        (1..=MAX_KEYPOINTS).contains(&k),
        "--keypoints {k}: allowed 1..={MAX_KEYPOINTS}"
    );
    let (obs, goal) = runtime::features::synthetic_pair(k, k, k / 2, MAX_DESC_DIM, 11);
    let code = DescriptorCode::default_for(MAX_DESC_DIM);
    let rule = match rule {
        "cosine" => MatchRule::default(),
        "ratio" => MatchRule::Ratio {
            ratio: runtime::features::DEFAULT_RATIO,
        },
        other => anyhow::bail!("--rule {other:?}: allowed \"cosine\" or \"ratio\""),
    };
    let mut m = MatchSet::default();
    for _ in 0..50 {
        match_features(&obs, &goal, &code, rule, k, &mut m);
    }
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let c0 = kprl::bench::thread_cpu_ns();
        match_features(std::hint::black_box(&obs), &goal, &code, rule, k, &mut m);
        t.push(kprl::bench::thread_cpu_ns().saturating_sub(c0));
    }
    t.sort_unstable();
    let (p50, p99) = (quantile(&t, 0.5), quantile(&t, 0.99));
    let flop = 2.0 * (k * k * MAX_DESC_DIM) as f64;
    if json {
        println!(
            "{}",
            json!({"keypoints": k, "dim": MAX_DESC_DIM, "rule": rule.to_string(), "iters": iters, "matches": m.n_match(),
                   "p50_ns": p50, "p99_ns": p99, "gflops_p50": flop / p50.max(1) as f64})
        );
    } else {
        println!(
            "match_features {k} x {k} x {MAX_DESC_DIM}, {rule} ({} matches): p50 {} p99 {} (thread CPU, {iters} runs), {:.1} GFLOP/s at p50",
            m.n_match(),
            fmt_ns(p50),
            fmt_ns(p99),
            flop / p50.max(1) as f64
        );
    }
    Ok(())
}

/// f32 FLOP/s of one thread running FMAs back to back (see `Cmd::Peak`).
fn peak(reps: usize, json: bool) -> Result<()> {
    #[cfg(target_arch = "x86_64")]
    {
        anyhow::ensure!(
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"),
            "this CPU has no AVX2 + FMA: no peak loop for it"
        );
        const ITERS: u64 = 4_000_000;
        // The widest FMA the CPU has sets the peak: onnxruntime uses AVX-512 where it exists,
        // and an AVX2-only peak would put it above 100 %.
        let avx512 = std::arch::is_x86_feature_detected!("avx512f");
        let mut best = [0.0f64; 2];
        let mut sink = 0.0f32;
        for _ in 0..reps.max(1) {
            for (wide, best) in best.iter_mut().enumerate() {
                if wide == 1 && !avx512 {
                    continue;
                }
                let c0 = kprl::bench::thread_cpu_ns();
                // SAFETY: AVX2 + FMA checked above, AVX-512F just now.
                sink += unsafe {
                    if wide == 1 {
                        fma_chains_avx512(ITERS)
                    } else {
                        fma_chains(ITERS)
                    }
                };
                let dt = kprl::bench::thread_cpu_ns().saturating_sub(c0).max(1) as f64;
                // 12 chains x (8 or 16) lanes x 2 FLOP per iteration.
                let lanes = if wide == 1 { 16 } else { 8 };
                *best = best.max((ITERS * 12 * lanes * 2) as f64 / dt);
            }
        }
        std::hint::black_box(sink);
        let peak = best[0].max(best[1]);
        if json {
            println!(
                "{}",
                json!({"gflops": peak, "avx2_gflops": best[0],
                       "avx512_gflops": avx512.then_some(best[1]), "reps": reps})
            );
        } else if avx512 {
            println!(
                "f32 FMA peak, one thread: {peak:.1} GFLOP/s (best of {reps}; AVX2 + FMA {:.1}, AVX-512F {:.1})",
                best[0], best[1]
            );
        } else {
            println!("f32 FMA peak, one thread: {peak:.1} GFLOP/s (best of {reps}, AVX2 + FMA; no AVX-512F)");
        }
        Ok(())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (reps, json);
        anyhow::bail!("kprl-bench peak has an x86-64 loop only")
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains_avx512(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm512_set1_ps(0.999_999);
    let b = _mm512_set1_ps(1e-7);
    let mut a = [_mm512_set1_ps(1.0); 12];
    for _ in 0..iters {
        for v in a.iter_mut() {
            *v = _mm512_fmadd_ps(*v, m, b);
        }
    }
    let mut s = _mm512_setzero_ps();
    for v in a {
        s = _mm512_add_ps(s, v);
    }
    _mm512_reduce_add_ps(s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm256_set1_ps(0.999_999);
    let b = _mm256_set1_ps(1e-7);
    let mut a = [_mm256_set1_ps(1.0); 12];
    for _ in 0..iters {
        for v in a.iter_mut() {
            *v = _mm256_fmadd_ps(*v, m, b);
        }
    }
    let mut s = _mm256_setzero_ps();
    for v in a {
        s = _mm256_add_ps(s, v);
    }
    let mut out = [0.0f32; 8];
    _mm256_storeu_ps(out.as_mut_ptr(), s);
    out.iter().sum()
}

/// The benchmark loop on the configured models, with the policy file's observation settings
/// adopted.
struct ModelBench {
    /// The effective config.
    cfg: Config,
    bench: SimBench<kprl::bench::BenchClock>,
    /// The extractor's and the policy's names.
    ext: String,
    pol: String,
    /// The frame size.
    size: (u32, u32),
}

fn bench_on_models(cfg: &Config, via_can: bool, seed: u64) -> Result<ModelBench> {
    let mut cfg = cfg.clone();
    kprl::wiring::adopt_policy_observation(&mut cfg)?;
    let extractor = kprl::wiring::build_extractor(&cfg)?;
    let policy = kprl::wiring::build_policy(&cfg, extractor.global_dim())?;
    let (ext, pol) = (extractor.name().to_string(), policy.name().to_string());
    let size = extractor.input_size();
    let bench = SimBench::new(
        kprl::bench::BenchClock::new(),
        &cfg,
        extractor,
        policy,
        via_can,
        8,
        seed,
    )?;
    Ok(ModelBench {
        cfg,
        bench,
        ext,
        pol,
        size,
    })
}
