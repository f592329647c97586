//! Pixel conversions for the camera: YUYV and MJPEG to RGB8, centre-crop + bilinear resize.
//!
//! They run on the capture thread, never in the control step, into buffers allocated once.

use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// The formats the camera path accepts from a device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// YUV 4:2:2 packed, Y0 U Y1 V: 2 bytes per pixel (V4L2 `YUYV`).
    Yuyv,
    /// Motion-JPEG: each buffer is one JPEG image (V4L2 `MJPG`).
    Mjpeg,
    /// Packed RGB8 (V4L2 `RGB3`), 3 bytes per pixel.
    Rgb24,
}

impl PixelFormat {
    /// The V4L2 FourCC.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Mjpeg => *b"MJPG",
            PixelFormat::Rgb24 => *b"RGB3",
        }
    }
    pub fn from_fourcc(f: [u8; 4]) -> Option<Self> {
        match &f {
            b"YUYV" => Some(PixelFormat::Yuyv),
            b"MJPG" => Some(PixelFormat::Mjpeg),
            b"RGB3" => Some(PixelFormat::Rgb24),
            _ => None,
        }
    }
}

/// A buffer that does not convert. Static texts: these happen per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error("raw buffer has {got} bytes, {format:?} {width}x{height} needs {need}")]
    ShortBuffer {
        format: PixelFormat,
        width: u32,
        height: u32,
        need: usize,
        got: usize,
    },
    #[error("MJPEG frame does not decode: {0}")]
    Jpeg(&'static str),
    #[error("MJPEG frame is {got_w}x{got_h}, the stream is {want_w}x{want_h}")]
    JpegSize {
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
}

#[inline]
fn clamp_u8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// YUYV (BT.601, limited range, as webcams send) to RGB8. `dst` is `w*h*3` bytes.
pub fn yuyv_to_rgb(
    src: &[u8],
    width: u32,
    height: u32,
    dst: &mut [u8],
) -> Result<(), ConvertError> {
    let px = width as usize * height as usize;
    let need = px * 2;
    if src.len() < need || dst.len() < px * 3 {
        return Err(ConvertError::ShortBuffer {
            format: PixelFormat::Yuyv,
            width,
            height,
            need,
            got: src.len(),
        });
    }
    for (quad, out) in src[..need].chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
        let (y0, u, y1, v) = (
            quad[0] as i32,
            quad[1] as i32 - 128,
            quad[2] as i32,
            quad[3] as i32 - 128,
        );
        for (i, y) in [y0, y1].into_iter().enumerate() {
            let c = 298 * (y - 16);
            out[i * 3] = clamp_u8((c + 409 * v + 128) >> 8);
            out[i * 3 + 1] = clamp_u8((c - 100 * u - 208 * v + 128) >> 8);
            out[i * 3 + 2] = clamp_u8((c + 516 * u + 128) >> 8);
        }
    }
    Ok(())
}

/// Decodes one MJPEG buffer to RGB8 into `dst` (`w*h*3` bytes), checking its size.
pub fn mjpeg_to_rgb(
    src: &[u8],
    width: u32,
    height: u32,
    dst: &mut [u8],
) -> Result<(), ConvertError> {
    let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut dec = JpegDecoder::new_with_options(ZCursor::new(src), opts);
    dec.decode_headers()
        .map_err(|_| ConvertError::Jpeg("bad JPEG headers"))?;
    let (w, h) = dec
        .dimensions()
        .ok_or(ConvertError::Jpeg("no image dimensions"))?;
    if w as u32 != width || h as u32 != height {
        return Err(ConvertError::JpegSize {
            got_w: w as u32,
            got_h: h as u32,
            want_w: width,
            want_h: height,
        });
    }
    let need = w * h * 3;
    if dst.len() < need {
        return Err(ConvertError::ShortBuffer {
            format: PixelFormat::Mjpeg,
            width,
            height,
            need,
            got: dst.len(),
        });
    }
    dec.decode_into(&mut dst[..need])
        .map_err(|_| ConvertError::Jpeg("corrupt JPEG data"))
}

/// Centre-crops `src` (RGB8, `sw`x`sh`) to the aspect ratio of `dw`x`dh` and resizes it
/// bilinearly into `dst` (RGB8, `dw*dh*3` bytes). Panic-free for any sizes >= 1.
pub fn crop_resize_rgb(src: &[u8], sw: u32, sh: u32, dst: &mut [u8], dw: u32, dh: u32) {
    let (sw, sh, dw, dh) = (
        sw.max(1) as f32,
        sh.max(1) as f32,
        dw.max(1) as usize,
        dh.max(1) as usize,
    );
    // Largest centred window with the output's aspect ratio.
    let target = dw as f32 / dh as f32;
    let (cw, ch) = if sw / sh > target {
        (sh * target, sh)
    } else {
        (sw, sw / target)
    };
    let (x0, y0) = ((sw - cw) * 0.5, (sh - ch) * 0.5);
    let (sx, sy) = (cw / dw as f32, ch / dh as f32);
    let swu = sw as usize;
    let shu = sh as usize;
    let at =
        |x: usize, y: usize, c: usize| src.get((y * swu + x) * 3 + c).copied().unwrap_or(0) as f32;
    for y in 0..dh {
        let fy = (y0 + (y as f32 + 0.5) * sy - 0.5).clamp(0.0, sh - 1.0);
        let (y_a, ty) = (fy.floor() as usize, fy - fy.floor());
        let y_b = (y_a + 1).min(shu - 1);
        for x in 0..dw {
            let fx = (x0 + (x as f32 + 0.5) * sx - 0.5).clamp(0.0, sw - 1.0);
            let (x_a, tx) = (fx.floor() as usize, fx - fx.floor());
            let x_b = (x_a + 1).min(swu - 1);
            for c in 0..3 {
                let top = at(x_a, y_a, c) * (1.0 - tx) + at(x_b, y_a, c) * tx;
                let bot = at(x_a, y_b, c) * (1.0 - tx) + at(x_b, y_b, c) * tx;
                if let Some(o) = dst.get_mut((y * dw + x) * 3 + c) {
                    *o = (top * (1.0 - ty) + bot * ty + 0.5) as u8;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_known_colours() {
        // Black, white, and a saturated red pair (BT.601 limited range).
        let src = [16, 128, 235, 128, 81, 90, 81, 240];
        let mut rgb = [0u8; 12];
        yuyv_to_rgb(&src, 4, 1, &mut rgb).unwrap();
        assert_eq!(&rgb[..3], &[0, 0, 0]);
        assert_eq!(&rgb[3..6], &[255, 255, 255]);
        let red = &rgb[6..9];
        assert!(red[0] > 240 && red[1] < 10 && red[2] < 10, "{red:?}");
        assert!(matches!(
            yuyv_to_rgb(&src[..6], 4, 1, &mut rgb),
            Err(ConvertError::ShortBuffer {
                need: 8,
                got: 6,
                ..
            })
        ));
    }

    #[test]
    fn crop_resize_keeps_the_centre_and_constant_images() {
        // 4x2 source: left half red, right half blue; resizing to 2x2 crops the centre
        // square (columns 1..3), giving one red and one blue column.
        let mut src = Vec::new();
        for _y in 0..2 {
            for x in 0..4 {
                src.extend_from_slice(if x < 2 { &[255, 0, 0] } else { &[0, 0, 255] });
            }
        }
        let mut dst = [0u8; 12];
        crop_resize_rgb(&src, 4, 2, &mut dst, 2, 2);
        assert_eq!(&dst[..3], &[255, 0, 0]);
        assert_eq!(&dst[3..6], &[0, 0, 255]);
        let grey = vec![77u8; 64 * 48 * 3];
        let mut out = vec![0u8; 20 * 20 * 3];
        crop_resize_rgb(&grey, 64, 48, &mut out, 20, 20);
        assert!(out.iter().all(|&v| v == 77));
    }

    #[test]
    fn garbage_jpeg_is_an_error_not_a_panic() {
        let mut dst = vec![0u8; 8 * 8 * 3];
        assert!(mjpeg_to_rgb(&[0xFF, 0xD8, 1, 2, 3], 8, 8, &mut dst).is_err());
        assert!(mjpeg_to_rgb(&[], 8, 8, &mut dst).is_err());
    }
}
