//! The CAN bus seam: one frame type, one error enum, one trait, two transports.
//!
//! [`CanBus`] is implemented by [`crate::socketcan_bus::SocketCanBus`] (Linux SocketCAN) and
//! by [`crate::inproc::InProcPort`] (an in-process bus for tests and the simulator). Protocol
//! code (`crate::odrive`) only sees this trait, so the same code runs on both.
//!
//! Invariants every implementation keeps:
//! - [`CanBus::try_send`] never blocks. A full transmit queue is [`CanError::WouldBlock`]; the
//!   caller decides what to do (the drive base never busy-retries inside the control loop).
//! - While the controller is bus-off, `try_send` refuses frames with [`CanError::BusOff`]
//!   instead of queueing them: frames queued while the bus is down would go out, stale, when
//!   it comes back.
//! - Error frames are consumed by the transport and folded into [`CanBus::state`] and
//!   [`CanBus::stats`]; `recv_timeout` only returns data and remote frames.
//! - Nothing here allocates per frame.

use core::fmt;
use core::time::Duration;
use runtime::hal::HalError;
use runtime::msg::Instant;

/// Largest standard (11-bit) identifier.
pub const MAX_STD_ID: u16 = 0x7FF;

/// Why a [`CanFrame`] could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("CAN id {0:#x} does not fit in 11 bits (max 0x7ff)")]
    IdTooLarge(u16),
    #[error("CAN payload of {0} bytes is longer than 8")]
    TooLong(usize),
}

/// A classic CAN 2.0A frame: 11-bit id, 0-8 data bytes (or a remote request with a DLC).
///
/// Fixed size and `Copy`: frames are passed by value on the hot path without allocating.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    id: u16,
    len: u8,
    rtr: bool,
    data: [u8; 8],
    timestamp: Instant,
}

impl CanFrame {
    /// A data frame. Fails if `id` needs more than 11 bits or `data` is longer than 8 bytes.
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameError> {
        if id > MAX_STD_ID {
            return Err(FrameError::IdTooLarge(id));
        }
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Ok(CanFrame {
            id,
            len: data.len() as u8,
            rtr: false,
            data: buf,
            timestamp: Instant::ZERO,
        })
    }

    /// A remote (RTR) request frame with data length code `dlc` (0-8) and no data.
    pub fn remote(id: u16, dlc: u8) -> Result<Self, FrameError> {
        if id > MAX_STD_ID {
            return Err(FrameError::IdTooLarge(id));
        }
        if dlc > 8 {
            return Err(FrameError::TooLong(dlc as usize));
        }
        Ok(CanFrame {
            id,
            len: dlc,
            rtr: true,
            data: [0; 8],
            timestamp: Instant::ZERO,
        })
    }

    /// The 11-bit identifier.
    pub fn id(&self) -> u16 {
        self.id
    }
    /// Data length code: the payload length, or for a remote frame the requested length.
    pub fn dlc(&self) -> u8 {
        self.len
    }
    /// The payload (empty for remote frames, whatever their DLC).
    pub fn data(&self) -> &[u8] {
        if self.rtr {
            &[]
        } else {
            &self.data[..self.len as usize]
        }
    }
    pub fn is_remote(&self) -> bool {
        self.rtr
    }
    /// When the frame was received (or put on the wire, for the in-process bus), on the
    /// transport's clock; [`Instant::ZERO`] for a frame that has not been through a bus.
    pub fn timestamp(&self) -> Instant {
        self.timestamp
    }
    pub fn with_timestamp(mut self, t: Instant) -> Self {
        self.timestamp = t;
        self
    }
}

impl fmt::Debug for CanFrame {
    // candump-like: `02D [8] 00 00 20 C0 00 00 80 3E`, so test failures read like a capture.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:03X} [{}]", self.id, self.len)?;
        if self.rtr {
            write!(f, " remote")?;
        } else {
            for b in self.data() {
                write!(f, " {b:02X}")?;
            }
        }
        write!(f, " @{}", self.timestamp)
    }
}

/// CAN controller error state (ISO 11898 fault confinement), as far as the transport knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BusState {
    /// Normal operation.
    #[default]
    ErrorActive,
    /// An error counter passed 96: still working, but the bus is unhealthy.
    ErrorWarning,
    /// An error counter passed 127: the controller only sends passive error flags.
    ErrorPassive,
    /// The transmit error counter passed 255: the controller is off the bus until restarted
    /// (SocketCAN `restart-ms`, or `ip link set canX type can restart`).
    BusOff,
}

/// Errors from a [`CanBus`]. `Copy` and string-free: built on the hot path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CanError {
    /// The transmit queue is full (SocketCAN `ENOBUFS`/`EAGAIN`); the frame was not queued.
    #[error("CAN transmit queue full")]
    WouldBlock,
    /// The controller is bus-off; nothing is sent or received until it restarts.
    #[error("CAN controller is bus-off")]
    BusOff,
    /// The interface went away or is down (`ENETDOWN`, `ENODEV`, detached port).
    #[error("CAN interface down or gone")]
    Down,
    /// Any other OS error from a socket call.
    #[error("CAN {op}: os error {code}")]
    Io { op: &'static str, code: i32 },
    /// [`CanBus::flush_link`] could not take the link down and up: the transport has no
    /// such operation, or SocketCAN refused it (`EPERM`: the process lacks `CAP_NET_ADMIN`).
    #[error("CAN link flush refused: {why}")]
    FlushRefused { why: &'static str },
}

impl CanError {
    /// The HAL error the drive base reports for this bus error.
    pub fn to_hal(self) -> HalError {
        match self {
            CanError::WouldBlock => HalError::WouldBlock {
                what: "CAN transmit queue",
            },
            CanError::BusOff => HalError::Disconnected {
                what: "CAN bus (controller bus-off)",
            },
            CanError::Down => HalError::Disconnected {
                what: "CAN interface",
            },
            // Name the bus in the HAL error: "send" alone does not say what failed.
            CanError::Io { op, code } => HalError::Io {
                what: match op {
                    "send" => "CAN send",
                    "receive" => "CAN receive",
                    _ => "CAN I/O",
                },
                code,
            },
            CanError::FlushRefused { why } => HalError::Disconnected { what: why },
        }
    }
}

impl From<CanError> for HalError {
    fn from(e: CanError) -> Self {
        e.to_hal()
    }
}

/// Counters a transport keeps. Monotonic; read them to see drops and bus trouble.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BusStats {
    /// Frames accepted by `try_send`.
    pub tx_frames: u64,
    /// `try_send` calls refused with `WouldBlock`.
    pub tx_would_block: u64,
    /// Frames discarded from our own transmit queue by [`CanBus::discard_pending_tx`].
    pub tx_discarded: u64,
    /// Data/remote frames returned by `recv_timeout`.
    pub rx_frames: u64,
    /// Frames lost because our receive queue was full (kernel `rx_overflow` / in-process).
    pub rx_dropped: u64,
    /// Error frames seen (SocketCAN) or error events injected (in-process).
    pub error_frames: u64,
    /// Times the controller went bus-off.
    pub bus_off_count: u64,
    /// Times the controller came back from bus-off.
    pub restart_count: u64,
    /// Times [`CanBus::flush_link`] took the link down and up.
    pub link_flushes: u64,
}

/// A CAN transport. See the module docs for the invariants.
pub trait CanBus {
    /// Queues `frame` for transmission without blocking.
    fn try_send(&mut self, frame: &CanFrame) -> Result<(), CanError>;
    /// Returns the next received data or remote frame, waiting at most `timeout`
    /// (`Duration::ZERO` polls). `Ok(None)` means nothing arrived in time. Error frames are
    /// consumed here and update [`CanBus::state`]; while bus-off this returns
    /// `Err(CanError::BusOff)`.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, CanError>;
    /// The controller state as last reported.
    fn state(&self) -> BusState;
    fn stats(&self) -> BusStats;
    /// Drops frames this endpoint queued that have not reached the wire yet, and returns how
    /// many. Called after a fault so stale setpoints do not go out after the stop frames.
    /// Transports that cannot reach their queue (SocketCAN's qdisc) return 0; they rely on
    /// refusing sends while bus-off instead.
    fn discard_pending_tx(&mut self) -> usize;
    /// Drops every frame between this endpoint and the wire (our queue, the kernel's queue
    /// and the controller's buffers) and restarts the controller, by taking the link down
    /// and up; returns how many queued frames were dropped, where the transport can count
    /// them. The drive base calls it on bus-off, so that the first frames after the restart
    /// are its stop and not setpoints queued before the fault, which
    /// [`CanBus::discard_pending_tx`] cannot reach on SocketCAN. The default refuses.
    fn flush_link(&mut self) -> Result<usize, CanError> {
        Err(CanError::FlushRefused {
            why: "this CAN transport cannot take its link down and up",
        })
    }
}

/// A borrowed or boxed bus is the bus: every call goes to the one behind it.
macro_rules! forward_can_bus {
    ($($ty:ty),+) => {$(
        impl<T: CanBus + ?Sized> CanBus for $ty {
            fn try_send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
                (**self).try_send(frame)
            }
            fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, CanError> {
                (**self).recv_timeout(timeout)
            }
            fn state(&self) -> BusState {
                (**self).state()
            }
            fn stats(&self) -> BusStats {
                (**self).stats()
            }
            fn discard_pending_tx(&mut self) -> usize {
                (**self).discard_pending_tx()
            }
            fn flush_link(&mut self) -> Result<usize, CanError> {
                (**self).flush_link()
            }
        }
    )+};
}
forward_can_bus!(&mut T, Box<T>);

// ---- Linux error-frame decoding (linux/can/error.h), pure so it is testable without a kernel.

/// `CAN_ERR_FLAG`: set in `can_id` of an error frame.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// `CAN_ERR_MASK`: the error classes, all enabled when subscribing to error frames.
pub const CAN_ERR_MASK: u32 = 0x1FFF_FFFF;

/// Error classes in the `can_id` of an error frame.
pub mod err_class {
    pub const TX_TIMEOUT: u32 = 0x001;
    pub const LOSTARB: u32 = 0x002;
    pub const CRTL: u32 = 0x004;
    pub const PROT: u32 = 0x008;
    pub const TRX: u32 = 0x010;
    pub const ACK: u32 = 0x020;
    pub const BUSOFF: u32 = 0x040;
    pub const BUSERROR: u32 = 0x080;
    pub const RESTARTED: u32 = 0x100;
    pub const CNT: u32 = 0x200;
}

/// Controller problems in `data[1]` when [`err_class::CRTL`] is set.
pub mod ctrl {
    pub const RX_OVERFLOW: u8 = 0x01;
    pub const TX_OVERFLOW: u8 = 0x02;
    pub const RX_WARNING: u8 = 0x04;
    pub const TX_WARNING: u8 = 0x08;
    pub const RX_PASSIVE: u8 = 0x10;
    pub const TX_PASSIVE: u8 = 0x20;
    /// Back to error-active.
    pub const ACTIVE: u8 = 0x40;
}

/// What one SocketCAN error frame says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ErrorFrameReport {
    /// The error classes set (`err_class::*`).
    pub classes: u32,
    /// Controller problem bits (`ctrl::*`), 0 if not reported.
    pub controller: u8,
    /// Transmit / receive error counters, when the frame carries them.
    pub counters: Option<(u8, u8)>,
    /// The state this frame moves the controller to, if it implies one.
    pub new_state: Option<BusState>,
    /// The receive queue of the controller overflowed (frames were lost).
    pub rx_overflow: bool,
}

/// Decodes an error frame's `can_id` (with or without `CAN_ERR_FLAG`) and data.
/// Never panics: short data just means fewer details.
pub fn decode_error_frame(can_id: u32, data: &[u8]) -> ErrorFrameReport {
    let classes = can_id & CAN_ERR_MASK;
    let byte = |i: usize| data.get(i).copied().unwrap_or(0);
    let controller = if classes & err_class::CRTL != 0 {
        byte(1)
    } else {
        0
    };
    let counters = if classes & err_class::CNT != 0 && data.len() >= 8 {
        Some((byte(6), byte(7)))
    } else {
        None
    };
    // Most severe first: a frame can carry several classes.
    let new_state = if classes & err_class::BUSOFF != 0 {
        Some(BusState::BusOff)
    } else if controller & (ctrl::RX_PASSIVE | ctrl::TX_PASSIVE) != 0 {
        Some(BusState::ErrorPassive)
    } else if controller & (ctrl::RX_WARNING | ctrl::TX_WARNING) != 0 {
        Some(BusState::ErrorWarning)
    } else if classes & err_class::RESTARTED != 0 || controller & ctrl::ACTIVE != 0 {
        Some(BusState::ErrorActive)
    } else {
        None
    };
    ErrorFrameReport {
        classes,
        controller,
        counters,
        new_state,
        rx_overflow: controller & ctrl::RX_OVERFLOW != 0,
    }
}

/// Applies an error report to a transport's state and counters.
pub(crate) fn apply_error_report(state: &mut BusState, stats: &mut BusStats, r: &ErrorFrameReport) {
    stats.error_frames += 1;
    if r.rx_overflow {
        stats.rx_dropped += 1;
    }
    if let Some(s) = r.new_state {
        if s == BusState::BusOff && *state != BusState::BusOff {
            stats.bus_off_count += 1;
        }
        if *state == BusState::BusOff && s != BusState::BusOff {
            stats.restart_count += 1;
        }
        *state = s;
    }
}

// ---- candump log format (can-utils `candump -l`), for the in-process bus's `--can-log`.

/// Writes `f` as one candump log line: `(seconds.micros) IFACE ID#HEXDATA`, with the frame's
/// timestamp, a 3-digit upper-case hex id and upper-case data bytes; a remote frame is
/// `ID#R` followed by its DLC digit when that is non-zero (as can-utils' `sprint_canframe`).
/// This is the format `canplayer`, `log2asc` and python-can's `CanutilsLogReader` read.
pub fn write_candump_line(
    w: &mut dyn std::io::Write,
    iface: &str,
    f: &CanFrame,
) -> std::io::Result<()> {
    let ns = f.timestamp().as_nanos();
    write!(
        w,
        "({}.{:06}) {} {:03X}#",
        ns / 1_000_000_000,
        (ns % 1_000_000_000) / 1_000,
        iface,
        f.id()
    )?;
    if f.is_remote() {
        w.write_all(b"R")?;
        if f.dlc() > 0 {
            write!(w, "{}", f.dlc())?;
        }
    } else {
        for b in f.data() {
            write!(w, "{b:02X}")?;
        }
    }
    w.write_all(b"\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_limits_are_enforced() {
        assert_eq!(
            CanFrame::new(0x800, &[]),
            Err(FrameError::IdTooLarge(0x800))
        );
        assert_eq!(CanFrame::new(1, &[0; 9]), Err(FrameError::TooLong(9)));
        assert_eq!(CanFrame::remote(1, 9), Err(FrameError::TooLong(9)));
        let f = CanFrame::new(0x7FF, &[1, 2, 3]).unwrap();
        assert_eq!((f.id(), f.dlc(), f.data()), (0x7FF, 3, &[1u8, 2, 3][..]));
        let r = CanFrame::remote(0x29, 8).unwrap();
        assert!(r.is_remote());
        assert_eq!((r.dlc(), r.data().len()), (8, 0));
    }

    #[test]
    fn error_frames_decode_to_states() {
        let off = decode_error_frame(CAN_ERR_FLAG | err_class::BUSOFF, &[0; 8]);
        assert_eq!(off.new_state, Some(BusState::BusOff));
        let passive = decode_error_frame(
            CAN_ERR_FLAG | err_class::CRTL | err_class::CNT,
            &[0, ctrl::TX_PASSIVE, 0, 0, 0, 0, 130, 4],
        );
        assert_eq!(passive.new_state, Some(BusState::ErrorPassive));
        assert_eq!(passive.counters, Some((130, 4)));
        let warn = decode_error_frame(err_class::CRTL, &[0, ctrl::RX_WARNING]);
        assert_eq!(warn.new_state, Some(BusState::ErrorWarning));
        let restarted = decode_error_frame(err_class::RESTARTED, &[]);
        assert_eq!(restarted.new_state, Some(BusState::ErrorActive));
        let overflow = decode_error_frame(err_class::CRTL, &[0, ctrl::RX_OVERFLOW]);
        assert!(overflow.rx_overflow);
        assert_eq!(overflow.new_state, None);
        // Short data never panics.
        let _ = decode_error_frame(u32::MAX, &[]);
    }

    #[test]
    fn applying_reports_counts_bus_off_and_restart() {
        let mut s = BusState::ErrorActive;
        let mut st = BusStats::default();
        apply_error_report(&mut s, &mut st, &decode_error_frame(err_class::BUSOFF, &[]));
        apply_error_report(&mut s, &mut st, &decode_error_frame(err_class::BUSOFF, &[]));
        assert_eq!((s, st.bus_off_count), (BusState::BusOff, 1));
        apply_error_report(
            &mut s,
            &mut st,
            &decode_error_frame(err_class::RESTARTED, &[]),
        );
        assert_eq!(
            (s, st.restart_count, st.error_frames),
            (BusState::ErrorActive, 1, 3)
        );
    }
    #[test]
    fn candump_lines_match_can_utils() {
        let mut out = Vec::new();
        let f = CanFrame::new(0x02D, &[0x00, 0x00, 0x20, 0xc0, 0x00, 0x00, 0x80, 0x3e])
            .unwrap()
            .with_timestamp(Instant(1_234_567_890_123));
        write_candump_line(&mut out, "can0", &f).unwrap();
        let r = CanFrame::remote(0x029, 8)
            .unwrap()
            .with_timestamp(Instant(999));
        write_candump_line(&mut out, "can0", &r).unwrap();
        let e = CanFrame::new(0x7FF, &[]).unwrap();
        write_candump_line(&mut out, "vcan1", &e).unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "(1234.567890) can0 02D#000020C00000803E\n(0.000000) can0 029#R8\n(0.000000) vcan1 7FF#\n"
        );
    }
}
