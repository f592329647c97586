//! The camera path with recorded buffers instead of a device: freshest-frame capture thread,
//! YUYV and a real MJPEG (encoded here) to RGB, crop/resize, stall and unplug handling.
//!
//! The source releases buffers only when the test says so, and the test waits on the
//! camera's own counters, so no assertion depends on how fast the machine is.

use kprl_drivers::camera::convert::PixelFormat;
use kprl_drivers::camera::{CameraConfig, FrameSource, RawBuffer, SourceFormat, ThreadedCamera};
use runtime::hal::{Camera, HalError};
use runtime::msg::{Frame, Instant};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// Buffers the test releases one by one; `unplug` makes the source report Disconnected.
#[derive(Default)]
struct Gate {
    released: usize,
    unplugged: bool,
}

struct Recorded {
    fmt: SourceFormat,
    frames: Vec<Vec<u8>>,
    next: usize,
    gate: Arc<(Mutex<Gate>, Condvar)>,
}

impl FrameSource for Recorded {
    fn format(&self) -> SourceFormat {
        self.fmt
    }
    fn next_buffer(&mut self, timeout: Duration) -> Result<RawBuffer<'_>, HalError> {
        let (m, cv) = &*self.gate;
        let mut g = m.lock().unwrap();
        let deadline = std::time::Instant::now() + timeout;
        while g.released <= self.next {
            if g.unplugged {
                return Err(HalError::Disconnected { what: "camera" });
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Err(HalError::Timeout {
                    what: "camera frame",
                });
            }
            g = cv.wait_timeout(g, left).unwrap().0;
        }
        let i = self.next;
        self.next += 1;
        Ok(RawBuffer {
            data: &self.frames[i % self.frames.len()],
            timestamp: Instant::from_nanos(1_000_000 * (i as u64 + 1)),
            seq: i as u64 + 1,
        })
    }
}

/// A camera thread over `frames` in `(width, height, pixel)` format, converting to
/// `out_size` frames, and the gate that releases the recorded frames to it.
fn start_recorded(
    (width, height, pixel): (u32, u32, PixelFormat),
    frames: Vec<Vec<u8>>,
    (out_w, out_h): (u32, u32),
    frame_timeout: Duration,
) -> (ThreadedCamera, Arc<(Mutex<Gate>, Condvar)>) {
    let gate = Arc::new((Mutex::new(Gate::default()), Condvar::new()));
    let src = Recorded {
        fmt: SourceFormat {
            width,
            height,
            pixel,
        },
        frames,
        next: 0,
        gate: gate.clone(),
    };
    let cfg = CameraConfig {
        width: out_w,
        height: out_h,
        frame_timeout,
    };
    (ThreadedCamera::start(src, cfg).unwrap(), gate)
}

fn release(gate: &Arc<(Mutex<Gate>, Condvar)>, n: usize) {
    gate.0.lock().unwrap().released += n;
    gate.1.notify_all();
}

/// Waits (bounded) until the capture thread has converted `n` frames.
fn wait_captured(cam: &ThreadedCamera, n: u64) {
    let t0 = std::time::Instant::now();
    while cam.stats().frames_captured < n {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "capture thread stuck: {:?}",
            cam.stats()
        );
        std::thread::yield_now();
    }
}

/// A flat YUYV frame of one colour given as (Y, U, V).
fn yuyv(w: u32, h: u32, (y, u, v): (u8, u8, u8)) -> Vec<u8> {
    (0..w * h / 2).flat_map(|_| [y, u, y, v]).collect()
}

#[test]
fn capture_returns_the_freshest_yuyv_frame_with_its_timestamp() {
    let (w, h) = (64, 48);
    // Five frames of increasing brightness (grey: U = V = 128).
    let frames: Vec<Vec<u8>> = (0..5)
        .map(|i| yuyv(w, h, (40 + 40 * i as u8, 128, 128)))
        .collect();
    let (mut cam, gate) = start_recorded(
        (w, h, PixelFormat::Yuyv),
        frames,
        (32, 32),
        Duration::from_millis(200),
    );
    assert_eq!(cam.resolution(), (32, 32));
    let mut out = Frame::new(32, 32);
    // The camera runs ahead of the loop: five frames arrive before the loop looks.
    release(&gate, 5);
    wait_captured(&cam, 5);
    cam.capture(&mut out).unwrap();
    assert_eq!(out.seq, 5, "the newest frame, not the oldest queued one");
    assert_eq!(out.t_capture, Instant::from_nanos(5_000_000));
    // Y = 200 grey -> (200-16)*298/256 = 214.
    assert!(
        out.rgb.iter().all(|&v| (213..=215).contains(&v)),
        "{:?}",
        &out.rgb[..6]
    );
    assert_eq!(cam.stats().frames_skipped, 4);
    // Nothing newer: a stalled camera is a timeout, not a stale frame and not a hang.
    assert_eq!(
        cam.capture(&mut out),
        Err(HalError::Timeout {
            what: "camera frame"
        })
    );
    release(&gate, 1);
    wait_captured(&cam, 6);
    cam.capture(&mut out).unwrap();
    assert_eq!(out.seq, 6);
    // Wrong-size output buffers are refused.
    let mut wrong = Frame::new(16, 16);
    assert!(matches!(
        cam.capture(&mut wrong),
        Err(HalError::FrameSize { .. })
    ));
}

#[test]
fn a_real_mjpeg_frame_decodes_and_resizes() {
    let (w, h) = (96u32, 64u32);
    // Left half red, right half blue, so the centre crop and resize are visible.
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    for _y in 0..h {
        for x in 0..w {
            rgb.extend_from_slice(if x < w / 2 {
                &[220, 30, 30]
            } else {
                &[30, 30, 220]
            });
        }
    }
    let mut jpeg = Vec::new();
    jpeg_encoder::Encoder::new(&mut jpeg, 90)
        .encode(&rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    assert_eq!(&jpeg[..2], &[0xFF, 0xD8], "a real JPEG");
    let (mut cam, gate) = start_recorded(
        (w, h, PixelFormat::Mjpeg),
        vec![jpeg, vec![0xFF, 0xD8, 0x00]],
        (32, 32),
        Duration::from_millis(200),
    );
    release(&gate, 1);
    wait_captured(&cam, 1);
    let mut out = Frame::new(32, 32);
    cam.capture(&mut out).unwrap();
    let px = |x: usize, y: usize| &out.rgb[(y * 32 + x) * 3..(y * 32 + x) * 3 + 3];
    let (l, r) = (px(4, 16), px(28, 16));
    assert!(l[0] > 180 && l[2] < 70, "left is red: {l:?}");
    assert!(r[2] > 180 && r[0] < 70, "right is blue: {r:?}");
    // A corrupt MJPEG buffer is counted and skipped; the loop sees a timeout, no panic.
    release(&gate, 1);
    let t0 = std::time::Instant::now();
    while cam.stats().convert_errors < 1 {
        assert!(t0.elapsed() < Duration::from_secs(10));
        std::thread::yield_now();
    }
    assert_eq!(
        cam.capture(&mut out),
        Err(HalError::Timeout {
            what: "camera frame"
        })
    );
}

#[test]
fn an_unplugged_camera_is_disconnected() {
    let (mut cam, gate) = start_recorded(
        (8, 8, PixelFormat::Yuyv),
        vec![yuyv(8, 8, (128, 128, 128))],
        (8, 8),
        Duration::from_secs(5),
    );
    gate.0.lock().unwrap().unplugged = true;
    gate.1.notify_all();
    let mut out = Frame::new(8, 8);
    assert_eq!(
        cam.capture(&mut out),
        Err(HalError::Disconnected { what: "camera" })
    );
}
