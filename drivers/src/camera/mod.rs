//! Camera: a capture thread that keeps only the freshest frame, over any [`FrameSource`].
//!
//! Why a thread: V4L2's `MmapStream::next()` hands out the *oldest* queued buffer, so a loop
//! slower than the camera would see frames N-1 periods stale. The thread dequeues as fast as
//! the camera delivers, converts (YUYV / MJPEG → RGB8), centre-crops and resizes to the
//! extractor input, and swaps the result into a single slot; [`ThreadedCamera::capture`]
//! copies the newest slot into the caller's frame without allocating.
//!
//! A stalled or unplugged camera never freezes the loop: `capture` waits at most
//! `frame_timeout` for a frame newer than the last one it returned, then reports
//! `HalError::Timeout { what: "camera frame" }` (and `Disconnected` once the source is gone),
//! so the loop stops the base.
//!
//! The V4L2 source (`v4l_source`, Linux, feature `v4l2`) is one [`FrameSource`]; tests use
//! recorded buffers through the same path.

pub mod convert;
#[cfg(all(target_os = "linux", feature = "v4l2"))]
pub mod v4l_source;

use convert::{crop_resize_rgb, mjpeg_to_rgb, yuyv_to_rgb, PixelFormat};
use core::time::Duration;
use runtime::hal::{Camera, HalError};
use runtime::msg::{Frame, Instant};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

/// What a source delivers: its negotiated format (the driver may change what was asked).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SourceFormat {
    pub width: u32,
    pub height: u32,
    pub pixel: PixelFormat,
}

/// One raw buffer from a source.
#[derive(Debug, Clone, Copy)]
pub struct RawBuffer<'a> {
    pub data: &'a [u8],
    /// Exposure time on the loop's clock.
    pub timestamp: Instant,
    /// Driver sequence number (gaps are frames the driver dropped).
    pub seq: u64,
}

/// A stream of raw camera buffers (a V4L2 device, or recorded buffers in tests).
pub trait FrameSource: Send + 'static {
    fn format(&self) -> SourceFormat;
    /// Waits at most `timeout` for the next buffer. `HalError::Timeout` when none came;
    /// `HalError::Disconnected` when the device is gone for good.
    fn next_buffer(&mut self, timeout: Duration) -> Result<RawBuffer<'_>, HalError>;
}

/// Settings of a [`ThreadedCamera`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraConfig {
    /// Output (extractor input) size; frames are centre-cropped to its aspect and resized.
    pub width: u32,
    pub height: u32,
    /// Longest `capture` waits for a new frame before reporting a stalled camera.
    pub frame_timeout: Duration,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 160,
            height: 120,
            frame_timeout: Duration::from_millis(500),
        }
    }
}

/// Capture counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraStats {
    /// Buffers converted by the thread.
    pub frames_captured: u64,
    /// Converted frames replaced by a newer one before `capture` took them.
    pub frames_skipped: u64,
    /// Buffers that did not convert (corrupt MJPEG, short buffer).
    pub convert_errors: u64,
    /// Source time-outs seen by the thread.
    pub source_timeouts: u64,
}

struct Slot {
    frame: Frame,
    /// Sequence number of the frame in `frame` (0 = none yet).
    fresh: u64,
    taken: u64,
    gone: Option<HalError>,
    stats: CameraStats,
}

struct Shared {
    slot: Mutex<Slot>,
    cv: Condvar,
    quit: AtomicBool,
}

fn lock(s: &Shared) -> MutexGuard<'_, Slot> {
    s.slot.lock().unwrap_or_else(|p| p.into_inner())
}

/// The camera the loop uses: see the module docs.
pub struct ThreadedCamera {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    cfg: CameraConfig,
    source_format: SourceFormat,
}

impl ThreadedCamera {
    /// Starts the capture thread on `source`. Allocates every buffer here, once.
    pub fn start(mut source: impl FrameSource, cfg: CameraConfig) -> std::io::Result<Self> {
        let fmt = source.format();
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot {
                frame: Frame::new(cfg.width, cfg.height),
                fresh: 0,
                taken: 0,
                gone: None,
                stats: CameraStats::default(),
            }),
            cv: Condvar::new(),
            quit: AtomicBool::new(false),
        });
        let sh = shared.clone();
        let thread = std::thread::Builder::new()
            .name("kprl-camera".into())
            .spawn(move || {
                let mut rgb = vec![0u8; fmt.width as usize * fmt.height as usize * 3];
                let mut back = Frame::new(cfg.width, cfg.height);
                let mut count = 0u64;
                // Poll the quit flag at least this often even when the camera is silent.
                let wait = cfg.frame_timeout.min(Duration::from_millis(100));
                while !sh.quit.load(Ordering::Relaxed) {
                    let buf = match source.next_buffer(wait) {
                        Ok(b) => b,
                        Err(HalError::Timeout { .. }) => {
                            lock(&sh).stats.source_timeouts += 1;
                            continue;
                        }
                        Err(e) => {
                            lock(&sh).gone = Some(e);
                            sh.cv.notify_all();
                            return;
                        }
                    };
                    let converted = match fmt.pixel {
                        PixelFormat::Yuyv => yuyv_to_rgb(buf.data, fmt.width, fmt.height, &mut rgb),
                        PixelFormat::Mjpeg => {
                            mjpeg_to_rgb(buf.data, fmt.width, fmt.height, &mut rgb)
                        }
                        PixelFormat::Rgb24 => {
                            let n = rgb.len();
                            if buf.data.len() >= n {
                                rgb.copy_from_slice(&buf.data[..n]);
                                Ok(())
                            } else {
                                Err(convert::ConvertError::ShortBuffer {
                                    format: PixelFormat::Rgb24,
                                    width: fmt.width,
                                    height: fmt.height,
                                    need: n,
                                    got: buf.data.len(),
                                })
                            }
                        }
                    };
                    let (t, seq) = (buf.timestamp, buf.seq);
                    if converted.is_err() {
                        lock(&sh).stats.convert_errors += 1;
                        continue;
                    }
                    crop_resize_rgb(
                        &rgb,
                        fmt.width,
                        fmt.height,
                        &mut back.rgb,
                        cfg.width,
                        cfg.height,
                    );
                    count += 1;
                    back.t_capture = t;
                    // Our own counter keeps "newer" monotonic even if the driver's wraps.
                    back.seq = seq;
                    let mut g = lock(&sh);
                    core::mem::swap(&mut g.frame, &mut back);
                    if g.fresh > g.taken {
                        g.stats.frames_skipped += 1;
                    }
                    g.fresh = count;
                    g.stats.frames_captured += 1;
                    drop(g);
                    sh.cv.notify_all();
                }
            })?;
        Ok(ThreadedCamera {
            shared,
            thread: Some(thread),
            cfg,
            source_format: fmt,
        })
    }

    /// The format the source delivers (as negotiated with the driver).
    pub fn source_format(&self) -> SourceFormat {
        self.source_format
    }

    pub fn stats(&self) -> CameraStats {
        lock(&self.shared).stats
    }
}

impl Camera for ThreadedCamera {
    fn resolution(&self) -> (u32, u32) {
        (self.cfg.width, self.cfg.height)
    }

    fn capture(&mut self, out: &mut Frame) -> Result<(), HalError> {
        if out.width != self.cfg.width || out.height != self.cfg.height {
            return Err(HalError::FrameSize {
                expected_w: self.cfg.width,
                expected_h: self.cfg.height,
                got_w: out.width,
                got_h: out.height,
            });
        }
        let mut g = lock(&self.shared);
        let deadline = std::time::Instant::now() + self.cfg.frame_timeout;
        while g.fresh <= g.taken {
            if let Some(e) = g.gone {
                return Err(e);
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Err(HalError::Timeout {
                    what: "camera frame",
                });
            }
            g = self
                .shared
                .cv
                .wait_timeout(g, left)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        out.copy_from(&g.frame);
        g.taken = g.fresh;
        Ok(())
    }
}

impl Drop for ThreadedCamera {
    fn drop(&mut self) {
        self.shared.quit.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
