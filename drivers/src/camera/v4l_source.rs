//! V4L2 device as a [`FrameSource`] (Linux, feature `v4l2`), plus device/format listing.
//!
//! Opening asks for a size and pixel format and then uses what the driver returns (drivers
//! may change either). The stream has a timeout, so an unplugged camera returns instead of
//! blocking `next()` forever. Buffer timestamps (CLOCK_MONOTONIC) are mapped onto the loop's
//! clock.

use super::convert::PixelFormat;
use super::{FrameSource, RawBuffer, SourceFormat};
use core::time::Duration;
use runtime::hal::{Clock, HalError};
use runtime::msg::Instant;
use v4l::buffer::Type;
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC};

/// Why a camera could not be opened. Set-up only, so it names the device.
#[derive(Debug, thiserror::Error)]
pub enum CameraOpenError {
    #[error("camera {path}: cannot open ({source}); list cameras with `kprl-run --list-cameras`")]
    Open {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("camera {path}: {op}: {source}")]
    Io {
        path: String,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("camera {path}: driver offers {fourcc:?}, kprl reads YUYV, MJPG or RGB3")]
    UnsupportedFormat { path: String, fourcc: String },
}

/// A V4L2 capture device streaming through mmap buffers.
pub struct V4lSource<C: Clock + Send + 'static> {
    stream: MmapStream<'static>,
    fmt: SourceFormat,
    clock: C,
    used: usize,
}

fn monotonic_now_ns() -> i128 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as i128 * 1_000_000_000 + ts.tv_nsec as i128
}

impl<C: Clock + Send + 'static> V4lSource<C> {
    /// Opens `path` asking for `width`x`height` in `pixel`, with `buffers` mmap buffers.
    pub fn open(
        path: &str,
        width: u32,
        height: u32,
        pixel: PixelFormat,
        buffers: u32,
        clock: C,
    ) -> Result<Self, CameraOpenError> {
        let io = |op: &'static str| {
            let path = path.to_owned();
            move |source| CameraOpenError::Io { path, op, source }
        };
        let dev = Device::with_path(path).map_err(|source| CameraOpenError::Open {
            path: path.to_owned(),
            source,
        })?;
        let mut want = dev.format().map_err(io("get format"))?;
        want.width = width;
        want.height = height;
        want.fourcc = FourCC::new(&pixel.fourcc());
        let got = dev.set_format(&want).map_err(io("set format"))?;
        let pixel = PixelFormat::from_fourcc(got.fourcc.repr).ok_or_else(|| {
            CameraOpenError::UnsupportedFormat {
                path: path.to_owned(),
                fourcc: got.fourcc.to_string(),
            }
        })?;
        let mut stream = MmapStream::with_buffers(&dev, Type::VideoCapture, buffers.max(2))
            .map_err(io("map buffers"))?;
        stream.set_timeout(Duration::from_millis(500));
        Ok(V4lSource {
            stream,
            fmt: SourceFormat {
                width: got.width,
                height: got.height,
                pixel,
            },
            clock,
            used: 0,
        })
    }
}

impl<C: Clock + Send + 'static> FrameSource for V4lSource<C> {
    fn format(&self) -> SourceFormat {
        self.fmt
    }

    fn next_buffer(&mut self, timeout: Duration) -> Result<RawBuffer<'_>, HalError> {
        self.stream
            .set_timeout(timeout.max(Duration::from_millis(1)));
        let (buf, meta) = match self.stream.next() {
            Ok(x) => x,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                return Err(HalError::Timeout {
                    what: "camera frame",
                })
            }
            Err(e) => {
                return Err(match e.raw_os_error() {
                    Some(libc::ENODEV) | Some(libc::EIO) | Some(libc::ENXIO) => {
                        HalError::Disconnected { what: "camera" }
                    }
                    code => HalError::Io {
                        what: "camera dequeue",
                        code: code.unwrap_or(-1),
                    },
                })
            }
        };
        // Map the driver's CLOCK_MONOTONIC stamp onto the loop clock: same offset as "now".
        let ts_ns =
            meta.timestamp.sec as i128 * 1_000_000_000 + meta.timestamp.usec as i128 * 1_000;
        let age = (monotonic_now_ns() - ts_ns).max(0) as u64;
        let t = Instant(self.clock.now().as_nanos().saturating_sub(age));
        self.used = (meta.bytesused as usize).min(buf.len());
        Ok(RawBuffer {
            data: &buf[..self.used],
            timestamp: t,
            seq: meta.sequence as u64,
        })
    }
}

/// One capture device and what it offers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraInfo {
    pub path: String,
    pub name: String,
    /// (FourCC, discrete sizes) per format the driver lists.
    pub formats: Vec<(String, Vec<(u32, u32)>)>,
}

/// Lists `/dev/video*` devices with their formats and frame sizes (for `--list-cameras`).
pub fn list_cameras() -> Vec<CameraInfo> {
    let mut out = Vec::new();
    for node in v4l::context::enum_devices() {
        let path = node.path().display().to_string();
        let name = node.name().unwrap_or_default();
        let mut formats = Vec::new();
        if let Ok(dev) = Device::with_path(node.path()) {
            for f in dev.enum_formats().unwrap_or_default() {
                let sizes = dev
                    .enum_framesizes(f.fourcc)
                    .unwrap_or_default()
                    .into_iter()
                    .flat_map(|s| s.size.to_discrete())
                    .map(|d| (d.width, d.height))
                    .collect();
                formats.push((f.fourcc.to_string(), sizes));
            }
        }
        out.push(CameraInfo {
            path,
            name,
            formats,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::clock::MonotonicClock;

    #[test]
    fn missing_device_is_a_typed_error_naming_it() {
        let err = V4lSource::open(
            "/dev/kprl-no-such-video",
            64,
            48,
            PixelFormat::Yuyv,
            4,
            MonotonicClock::new(),
        )
        .err()
        .expect("no such device");
        assert!(matches!(err, CameraOpenError::Open { .. }));
        assert!(err.to_string().contains("/dev/kprl-no-such-video"));
    }

    #[test]
    fn listing_without_devices_does_not_fail() {
        // On a machine with no cameras this is empty; with cameras every entry has a path.
        for c in list_cameras() {
            assert!(c.path.starts_with("/dev/"));
        }
    }
}
