//! Real-time knobs for the control-loop thread: `SCHED_FIFO` priority, CPU affinity and
//! memory locking (`kprl-run --rt-priority N --cpu K --mlock`).
//!
//! Two phases, so a typo never half-configures a robot:
//! 1. [`RtRequest::validate`] checks the values (priority in 1..=99, CPU in range) and fails
//!    with an [`RtError`] before anything is changed (`kprl-run` exits 2).
//! 2. [`RtRequest::apply`] applies each knob to the *calling thread* and reads back what it
//!    got. A knob the process is not permitted to use (not root, no `LimitRTPRIO` /
//!    `LimitMEMLOCK`, a cpuset that excludes the CPU) is a [`KnobOutcome::Degraded`] with the
//!    reason and a fix, never a crash: the loop runs, just without that guarantee.
//!
//! Inheritance (why): the priority is set with `SCHED_RESET_ON_FORK`, so threads the loop
//! thread starts later (camera capture, CAN reader) run `SCHED_OTHER` and cannot starve it.
//! The CPU affinity *is* inherited by those threads (they mostly sleep in `poll`/`ioctl`).
//! `--mlock` is process-wide. `--mlock` is attempted only where it cannot backfire: with
//! `MCL_FUTURE` under a finite `RLIMIT_MEMLOCK` and without `CAP_IPC_LOCK`, every later
//! allocation past the limit would fail, so then nothing is locked and a warning says why.

use std::fmt;

/// The `SCHED_FIFO` priority range on Linux.
pub const PRIORITY_RANGE: core::ops::RangeInclusive<i64> = 1..=99;

/// `SCHED_RESET_ON_FORK` (linux/sched.h; not exported by the libc crate for glibc targets).
#[cfg(target_os = "linux")]
const SCHED_RESET_ON_FORK: libc::c_int = 0x4000_0000;

/// `CAP_IPC_LOCK` (linux/capability.h): lock memory past `RLIMIT_MEMLOCK`.
#[cfg(target_os = "linux")]
const CAP_IPC_LOCK: u32 = 14;

/// A bad knob value or an OS refusal.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RtError {
    #[error("--rt-priority {0} is out of range: SCHED_FIFO priorities are 1..=99 (higher runs first; 50-80 is usual for a control loop)")]
    PriorityRange(i64),
    #[error("--cpu {cpu} is out of range: this machine has CPUs 0..={max}")]
    CpuRange { cpu: i64, max: usize },
    #[error("{call} failed: {}", errno_text(.errno))]
    Os { call: &'static str, errno: i32 },
    #[error("real-time knobs are only implemented for Linux")]
    Unsupported,
}

fn errno_text(errno: &i32) -> String {
    // io::Error's Display already ends in "(os error N)".
    std::io::Error::from_raw_os_error(*errno).to_string()
}

impl RtError {
    /// True when the OS refused for lack of privilege or limits (a degraded run, not a bug).
    pub fn is_permission(&self) -> bool {
        #[cfg(target_os = "linux")]
        if let RtError::Os { errno, .. } = self {
            return matches!(*errno, libc::EPERM | libc::EACCES | libc::ENOMEM);
        }
        false
    }
}

/// What the command line asked for (all off by default).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RtRequest {
    /// `SCHED_FIFO` priority, 1..=99.
    pub priority: Option<i64>,
    /// CPU index to pin the loop thread to.
    pub cpu: Option<i64>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub mlock: bool,
}

/// Which knob a [`KnobReport`] is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Knob {
    Priority,
    Cpu,
    Mlock,
}

impl Knob {
    pub fn flag(self) -> &'static str {
        match self {
            Knob::Priority => "--rt-priority",
            Knob::Cpu => "--cpu",
            Knob::Mlock => "--mlock",
        }
    }
}

/// How applying one knob went.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum KnobOutcome {
    /// Applied; the text says what the OS reports now (read back, not assumed).
    Applied(String),
    /// Not applied; the loop runs without it. The text says why and how to fix it.
    Degraded(String),
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct KnobReport {
    pub knob: Knob,
    pub outcome: KnobOutcome,
}

impl fmt::Display for KnobReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.outcome {
            KnobOutcome::Applied(s) => write!(f, "rt: {}: {s}", self.knob.flag()),
            KnobOutcome::Degraded(s) => write!(f, "warning: rt: {}: {s}", self.knob.flag()),
        }
    }
}

impl KnobReport {
    pub fn degraded(&self) -> bool {
        matches!(self.outcome, KnobOutcome::Degraded(_))
    }
}

impl RtRequest {
    pub fn is_empty(&self) -> bool {
        self.priority.is_none() && self.cpu.is_none() && !self.mlock
    }

    /// Checks the values without changing anything.
    pub fn validate(&self) -> Result<(), RtError> {
        if let Some(p) = self.priority {
            if !PRIORITY_RANGE.contains(&p) {
                return Err(RtError::PriorityRange(p));
            }
        }
        if let Some(cpu) = self.cpu {
            let n = configured_cpus();
            if cpu < 0 || cpu as u64 >= n as u64 {
                return Err(RtError::CpuRange {
                    cpu,
                    max: n.saturating_sub(1),
                });
            }
        }
        Ok(())
    }

    /// Validates, then applies each requested knob to the calling thread (mlock: the process)
    /// and reports what it got. Only a bad value is an error; an OS refusal is a
    /// [`KnobOutcome::Degraded`] report.
    pub fn apply(&self) -> Result<Vec<KnobReport>, RtError> {
        self.validate()?;
        let mut out = Vec::new();
        // Lock memory first: faults while setting up the rest are then already paid for.
        if self.mlock {
            out.push(KnobReport {
                knob: Knob::Mlock,
                outcome: apply_mlock(),
            });
        }
        if let Some(cpu) = self.cpu {
            out.push(KnobReport {
                knob: Knob::Cpu,
                outcome: apply_cpu(cpu as usize),
            });
        }
        if let Some(p) = self.priority {
            out.push(KnobReport {
                knob: Knob::Priority,
                outcome: apply_priority(p as i32),
            });
        }
        Ok(out)
    }
}

/// CPUs the kernel was configured with (online or not), at least 1.
pub fn configured_cpus() -> usize {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: sysconf has no memory-safety preconditions.
        let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) };
        if n > 0 {
            return n as usize;
        }
    }
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

#[cfg(target_os = "linux")]
fn last_errno(call: &'static str) -> RtError {
    RtError::Os {
        call,
        errno: std::io::Error::last_os_error().raw_os_error().unwrap_or(0),
    }
}

#[cfg(target_os = "linux")]
fn degraded(e: &RtError, consequence: &str, fix: &str) -> KnobOutcome {
    if e.is_permission() {
        KnobOutcome::Degraded(format!("not permitted ({e}); {consequence}. {fix}"))
    } else {
        KnobOutcome::Degraded(format!("{e}; {consequence}"))
    }
}

#[cfg(target_os = "linux")]
fn apply_priority(priority: i32) -> KnobOutcome {
    let consequence = "the loop runs SCHED_OTHER (ordinary time sharing)";
    let fix = "Run as root, or raise the RT priority limit: LimitRTPRIO=99 in the systemd unit, \
               or `@robot - rtprio 99` in /etc/security/limits.conf";
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO | SCHED_RESET_ON_FORK, &param) };
    if rc != 0 {
        return degraded(
            &last_errno("sched_setscheduler(SCHED_FIFO)"),
            consequence,
            fix,
        );
    }
    // Read back what the kernel now reports for this thread.
    // SAFETY: pid 0 is the calling thread.
    let policy = unsafe { libc::sched_getscheduler(0) };
    let mut got = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; `got` is a valid out-pointer.
    let rc = unsafe { libc::sched_getparam(0, &mut got) };
    if policy < 0 || rc != 0 {
        return degraded(&last_errno("sched_getscheduler"), consequence, fix);
    }
    let name = match policy & !SCHED_RESET_ON_FORK {
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_OTHER => "SCHED_OTHER",
        _ => "an unknown policy",
    };
    let reset = if policy & SCHED_RESET_ON_FORK != 0 {
        "; threads started later run SCHED_OTHER (SCHED_RESET_ON_FORK)"
    } else {
        ""
    };
    KnobOutcome::Applied(format!(
        "{name} priority {} on the loop thread{reset}",
        got.sched_priority
    ))
}

#[cfg(target_os = "linux")]
fn apply_cpu(cpu: usize) -> KnobOutcome {
    let consequence = "the loop thread may run on any CPU";
    let fix = "The CPU may be outside this process's cpuset (cgroup); pick one of the allowed \
               CPUs (`taskset -p $$`)";
    if cpu >= libc::CPU_SETSIZE as usize {
        return KnobOutcome::Degraded(format!(
            "CPU {cpu} is past CPU_SETSIZE ({}); {consequence}",
            libc::CPU_SETSIZE
        ));
    }
    // SAFETY: cpu_set_t is plain data; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: cpu < CPU_SETSIZE, checked above.
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: pid 0 is the calling thread; `set` is a valid cpu_set_t of the given size.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc != 0 {
        return degraded(&last_errno("sched_setaffinity"), consequence, fix);
    }
    // SAFETY: as above; `got` is a valid out-pointer.
    let mut got: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let rc =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut got) };
    if rc != 0 {
        return degraded(&last_errno("sched_getaffinity"), consequence, fix);
    }
    let cpus: Vec<String> = (0..libc::CPU_SETSIZE as usize)
        // SAFETY: i < CPU_SETSIZE.
        .filter(|&i| unsafe { libc::CPU_ISSET(i, &got) })
        .map(|i| i.to_string())
        .collect();
    KnobOutcome::Applied(format!(
        "loop thread pinned to CPU {} (threads started later inherit the pin)",
        cpus.join(",")
    ))
}

/// One field of /proc/self/status, e.g. `VmLck` or `CapEff`.
#[cfg(target_os = "linux")]
fn proc_status_field(name: &str) -> Option<String> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(':'))
        .map(|v| v.trim().to_string())
}

#[cfg(target_os = "linux")]
fn has_cap_ipc_lock() -> bool {
    proc_status_field("CapEff")
        .and_then(|hex| u64::from_str_radix(&hex, 16).ok())
        .is_some_and(|caps| caps & (1 << CAP_IPC_LOCK) != 0)
}

#[cfg(target_os = "linux")]
fn apply_mlock() -> KnobOutcome {
    let consequence = "memory is not locked: page faults can stall the loop";
    let fix = "Run as root, or set LimitMEMLOCK=infinity in the systemd unit \
               (or `@robot - memlock unlimited` in /etc/security/limits.conf)";
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `lim` is a valid out-pointer.
    let rc = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) };
    if rc != 0 {
        return degraded(&last_errno("getrlimit(RLIMIT_MEMLOCK)"), consequence, fix);
    }
    if lim.rlim_cur != libc::RLIM_INFINITY && !has_cap_ipc_lock() {
        // MCL_FUTURE under a finite limit makes every allocation past it fail (a crash in
        // the middle of a motion); refusing up front is the safe degradation.
        return KnobOutcome::Degraded(format!(
            "not permitted (RLIMIT_MEMLOCK is {} KiB and the process lacks CAP_IPC_LOCK; with \
             MCL_FUTURE, allocations past the limit would fail); {consequence}. {fix}",
            lim.rlim_cur / 1024
        ));
    }
    // SAFETY: mlockall has no memory-safety preconditions.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc != 0 {
        return degraded(
            &last_errno("mlockall(MCL_CURRENT|MCL_FUTURE)"),
            consequence,
            fix,
        );
    }
    let locked = proc_status_field("VmLck").unwrap_or_else(|| "? kB".into());
    KnobOutcome::Applied(format!(
        "mlockall(MCL_CURRENT|MCL_FUTURE): {locked} locked now, later allocations locked too"
    ))
}

#[cfg(not(target_os = "linux"))]
fn apply_priority(_: i32) -> KnobOutcome {
    KnobOutcome::Degraded(RtError::Unsupported.to_string())
}
#[cfg(not(target_os = "linux"))]
fn apply_cpu(_: usize) -> KnobOutcome {
    KnobOutcome::Degraded(RtError::Unsupported.to_string())
}
#[cfg(not(target_os = "linux"))]
fn apply_mlock() -> KnobOutcome {
    KnobOutcome::Degraded(RtError::Unsupported.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn priority_outside_1_to_99_is_refused_before_anything_changes() {
        for p in [0, 100, -1, 1000] {
            let r = RtRequest {
                priority: Some(p),
                ..Default::default()
            };
            assert_eq!(r.validate(), Err(RtError::PriorityRange(p)));
            assert!(r.apply().is_err());
        }
        for p in [1, 50, 99] {
            let r = RtRequest {
                priority: Some(p),
                ..Default::default()
            };
            assert_eq!(r.validate(), Ok(()));
        }
    }

    #[test]
    fn cpu_out_of_range_is_refused() {
        let n = configured_cpus();
        for cpu in [-1, n as i64, 1 << 20] {
            let r = RtRequest {
                cpu: Some(cpu),
                ..Default::default()
            };
            let e = r.validate().unwrap_err();
            assert_eq!(
                e,
                RtError::CpuRange {
                    cpu,
                    max: n.saturating_sub(1)
                }
            );
            assert!(e.to_string().contains("out of range"), "{e}");
        }
        let r = RtRequest {
            cpu: Some(0),
            ..Default::default()
        };
        assert_eq!(r.validate(), Ok(()));
    }

    #[test]
    fn empty_request_applies_nothing() {
        let r = RtRequest::default();
        assert!(r.is_empty());
        assert_eq!(r.apply(), Ok(vec![]));
    }

    /// Pinning one's own thread needs no privilege, so this runs for any user (in a thread
    /// of its own so the test harness's other threads keep their affinity).
    #[cfg(target_os = "linux")]
    #[test]
    fn cpu_pin_reads_back_the_cpu() {
        let report = std::thread::spawn(|| {
            RtRequest {
                cpu: Some(0),
                ..Default::default()
            }
            .apply()
        })
        .join()
        .unwrap()
        .unwrap();
        assert_eq!(report.len(), 1);
        assert_eq!(
            report[0].outcome,
            KnobOutcome::Applied(
                "loop thread pinned to CPU 0 (threads started later inherit the pin)".into()
            )
        );
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn os_errors_say_what_failed() {
        let e = RtError::Os {
            call: "sched_setscheduler(SCHED_FIFO)",
            errno: libc::EPERM,
        };
        assert!(e.is_permission());
        let s = e.to_string();
        assert!(
            s.starts_with("sched_setscheduler(SCHED_FIFO) failed: "),
            "{s}"
        );
        assert!(s.contains("(os error 1)"), "{s}");
    }
}
