//! Linux SocketCAN transport (`can0`, `vcan0`, ...), a thin wrapper over the `socketcan` crate.
//!
//! The socket is opened non-blocking with every error class subscribed, so bus-off and
//! controller problems arrive as error frames; they are decoded by the pure
//! [`crate::can::decode_error_frame`] and folded into [`CanBus::state`]. While the controller
//! is bus-off, [`CanBus::try_send`] refuses frames: anything queued in the kernel then would
//! go out stale when the bus comes back. The kernel queue itself cannot be flushed from a
//! socket, so [`CanBus::discard_pending_tx`] returns 0 here; [`CanBus::flush_link`] takes the
//! interface down and up over netlink instead (needs `CAP_NET_ADMIN`), which drops the qdisc
//! and the controller's buffers and restarts the controller.
//!
//! Untested against a kernel here: the build machines have no CAN support at all (no `vcan`,
//! no `vxcan`). The in-process bus with `kernel_tx_queue` models what this relies on.
//!
//! Received frames are stamped with the `Clock` passed to [`SocketCanBus::open`] at the moment
//! they are read (use the control loop's clock so the times compare).

use crate::can::{
    apply_error_report, decode_error_frame, BusState, BusStats, CanBus, CanError, CanFrame,
};
use core::time::Duration;
use runtime::hal::Clock;
use socketcan::{EmbeddedFrame, Frame as _, Socket, SocketOptions, StandardId};
use std::io;

/// Why a CAN interface could not be opened. Set-up only, so it names the interface.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error(
        "CAN interface {iface:?} not found; check `ip link show {iface}` (bring it up with \
         `ip link set {iface} up type can bitrate 500000 restart-ms 100`)"
    )]
    NoSuchInterface { iface: String },
    #[error(
        "opening CAN interface {iface:?}: this kernel has no SocketCAN support (load the `can` \
         and `can_raw` modules)"
    )]
    Unsupported { iface: String },
    #[error("opening CAN interface {iface:?}: {op}: {source}")]
    Io {
        iface: String,
        op: &'static str,
        #[source]
        source: io::Error,
    },
}

/// A raw CAN socket bound to one interface.
pub struct SocketCanBus<C: Clock> {
    sock: socketcan::CanSocket,
    iface: String,
    clock: C,
    state: BusState,
    stats: BusStats,
}

fn classify_open(iface: &str, op: &'static str, e: io::Error) -> OpenError {
    match e.raw_os_error() {
        Some(libc::ENODEV) => OpenError::NoSuchInterface {
            iface: iface.to_owned(),
        },
        Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT) => OpenError::Unsupported {
            iface: iface.to_owned(),
        },
        _ if e.kind() == io::ErrorKind::NotFound => OpenError::NoSuchInterface {
            iface: iface.to_owned(),
        },
        _ => OpenError::Io {
            iface: iface.to_owned(),
            op,
            source: e,
        },
    }
}

/// A netlink request's error as a [`CanError`]; `EPERM`/`EACCES` is the missing capability.
fn netlink_to_can(op: &'static str, e: &socketcan::Error) -> CanError {
    let errno = match e {
        socketcan::Error::Nl(socketcan::nl::NlError::Netlink { errno }) => Some(*errno),
        socketcan::Error::Io(io) => io.raw_os_error(),
        _ => None,
    };
    match errno {
        Some(libc::EPERM) | Some(libc::EACCES) => CanError::FlushRefused {
            why: "link down/up needs CAP_NET_ADMIN (deploy/kprl.service grants it)",
        },
        Some(libc::ENODEV) => CanError::Down,
        Some(code) => CanError::Io { op, code },
        None => CanError::Io { op, code: -1 },
    }
}

fn io_to_can(op: &'static str, e: &io::Error) -> CanError {
    match e.raw_os_error() {
        // EAGAIN / ENOBUFS: the socket buffer or the qdisc (txqueuelen) is full.
        Some(libc::EAGAIN) | Some(libc::ENOBUFS) => CanError::WouldBlock,
        // Interface down or removed.
        Some(libc::ENETDOWN) | Some(libc::ENODEV) | Some(libc::ENXIO) => CanError::Down,
        Some(code) => CanError::Io { op, code },
        None if e.kind() == io::ErrorKind::WouldBlock => CanError::WouldBlock,
        None => CanError::Io { op, code: -1 },
    }
}

impl<C: Clock> SocketCanBus<C> {
    /// Opens `iface` non-blocking, with all error frames subscribed.
    pub fn open(iface: &str, clock: C) -> Result<Self, OpenError> {
        // An empty or over-long name would otherwise surface as a confusing EINVAL.
        if iface.is_empty() || iface.len() >= 16 {
            return Err(OpenError::NoSuchInterface {
                iface: iface.to_owned(),
            });
        }
        let sock =
            socketcan::CanSocket::open(iface).map_err(|e| classify_open(iface, "open", e))?;
        sock.set_nonblocking(true)
            .map_err(|e| classify_open(iface, "set non-blocking", e))?;
        sock.set_error_filter_accept_all()
            .map_err(|e| classify_open(iface, "enable error frames", e))?;
        Ok(SocketCanBus {
            sock,
            iface: iface.to_owned(),
            clock,
            state: BusState::ErrorActive,
            stats: BusStats::default(),
        })
    }

    fn leave_bus_off(&mut self) {
        if self.state == BusState::BusOff {
            self.state = BusState::ErrorActive;
            self.stats.restart_count += 1;
        }
    }

    pub fn iface(&self) -> &str {
        &self.iface
    }

    fn to_socketcan(frame: &CanFrame) -> Option<socketcan::CanFrame> {
        let id = StandardId::new(frame.id())?;
        if frame.is_remote() {
            socketcan::CanFrame::new_remote(id, frame.dlc() as usize)
        } else {
            socketcan::CanFrame::new(id, frame.data())
        }
    }
}

impl<C: Clock> CanBus for SocketCanBus<C> {
    fn try_send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        if self.state == BusState::BusOff {
            return Err(CanError::BusOff);
        }
        // CanFrame guarantees an 11-bit id and <= 8 bytes, so this cannot fail.
        let f = Self::to_socketcan(frame).ok_or(CanError::Io {
            op: "build frame",
            code: libc::EINVAL,
        })?;
        match self.sock.write_frame(&f) {
            Ok(()) => {
                self.stats.tx_frames += 1;
                Ok(())
            }
            Err(e) => {
                let err = io_to_can("send", &e);
                if err == CanError::WouldBlock {
                    self.stats.tx_would_block += 1;
                }
                Err(err)
            }
        }
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, CanError> {
        // Error frames are consumed here; bound the loop so a storm of them cannot hold the
        // caller beyond one extra read per error frame.
        for _ in 0..64 {
            let read = if timeout.is_zero() {
                self.sock.read_frame()
            } else {
                self.sock.read_frame_timeout(timeout)
            };
            let f = match read {
                Ok(f) => f,
                Err(e) if e.kind() == io::ErrorKind::TimedOut => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    return if self.state == BusState::BusOff {
                        Err(CanError::BusOff)
                    } else {
                        Ok(None)
                    };
                }
                Err(e) if e.raw_os_error() == Some(libc::ENETDOWN) => {
                    // Every raw socket on the interface gets this once when the link goes
                    // down, e.g. for another handle's `flush_link`. Taking the link down
                    // resets the controller, so a bus-off seen before it is over (a new one
                    // comes as a new error frame); otherwise this handle would refuse to send
                    // for good, with no restart frame to clear it.
                    self.leave_bus_off();
                    return Err(CanError::Down);
                }
                Err(e) => return Err(io_to_can("receive", &e)),
            };
            if f.is_error_frame() {
                let r = decode_error_frame(f.raw_id(), f.data());
                apply_error_report(&mut self.state, &mut self.stats, &r);
                continue;
            }
            if f.is_extended() {
                // kprl speaks 11-bit ids only; someone else's 29-bit traffic is not ours.
                continue;
            }
            // A frame from the bus means the controller is on it again (after a link flush
            // no restart error frame comes).
            self.leave_bus_off();
            let id = (f.raw_id() & 0x7FF) as u16;
            let out = if f.is_remote_frame() {
                CanFrame::remote(id, f.dlc().min(8) as u8)
            } else {
                CanFrame::new(id, f.data())
            };
            if let Ok(out) = out {
                self.stats.rx_frames += 1;
                return Ok(Some(out.with_timestamp(self.clock.now())));
            }
        }
        Ok(None)
    }

    fn state(&self) -> BusState {
        self.state
    }

    fn stats(&self) -> BusStats {
        self.stats
    }

    fn discard_pending_tx(&mut self) -> usize {
        0
    }

    fn flush_link(&mut self) -> Result<usize, CanError> {
        use std::os::fd::AsRawFd;
        let link = socketcan::nl::CanInterface::open(&self.iface)
            .map_err(|e| netlink_to_can("link lookup", &e))?;
        link.bring_down()
            .map_err(|e| netlink_to_can("link down", &e))?;
        link.bring_up().map_err(|e| netlink_to_can("link up", &e))?;
        // The raw socket stays bound across down/up, but the down left ENETDOWN pending on
        // it; reading SO_ERROR clears it, so the next call does not report the link gone.
        let mut err: libc::c_int = 0;
        let mut len = core::mem::size_of::<libc::c_int>() as libc::socklen_t;
        // SAFETY: a valid socket fd and an int-sized out buffer with its length.
        unsafe {
            libc::getsockopt(
                self.sock.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_ERROR,
                (&mut err as *mut libc::c_int).cast(),
                &mut len,
            );
        }
        self.leave_bus_off();
        self.stats.link_flushes += 1;
        // The kernel does not say how many frames the down dropped.
        Ok(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::clock::MonotonicClock;

    #[test]
    fn missing_interface_is_a_typed_error_naming_it() {
        let err = SocketCanBus::open("kprlnope0", MonotonicClock::new())
            .err()
            .expect("no such interface on a test machine");
        match &err {
            OpenError::NoSuchInterface { iface } | OpenError::Unsupported { iface } => {
                assert_eq!(iface, "kprlnope0")
            }
            other => panic!("unexpected error kind: {other:?}"),
        }
        assert!(err.to_string().contains("kprlnope0"), "{err}");
    }

    #[test]
    fn os_errors_map_to_can_errors() {
        let e = |c| io::Error::from_raw_os_error(c);
        assert_eq!(io_to_can("send", &e(libc::ENOBUFS)), CanError::WouldBlock);
        assert_eq!(io_to_can("send", &e(libc::EAGAIN)), CanError::WouldBlock);
        assert_eq!(io_to_can("send", &e(libc::ENETDOWN)), CanError::Down);
        assert_eq!(
            io_to_can("send", &e(libc::EIO)),
            CanError::Io {
                op: "send",
                code: libc::EIO
            }
        );
        assert!(matches!(
            classify_open("x", "open", e(libc::ENODEV)),
            OpenError::NoSuchInterface { .. }
        ));
        assert!(matches!(
            classify_open("x", "open", e(libc::EAFNOSUPPORT)),
            OpenError::Unsupported { .. }
        ));
    }
}
