//! Camera pixel formats to the worker's packed RGB: YUYV (what UVC cameras, RealSense D4xx colour
//! streams among them, deliver uncompressed), RGB3 and BGR3.

use ml_worker::image::RgbImage;

/// A pixel format we take from a V4L2 device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 4:2:2 Y′CbCr, two pixels in four bytes (Y0 U Y1 V), BT.601 limited range.
    Yuyv,
    /// Packed 8-bit RGB.
    Rgb3,
    /// Packed 8-bit BGR.
    Bgr3,
}

impl PixelFormat {
    /// Every format, in the order we ask a device for them.
    pub const PREFERRED: [PixelFormat; 3] =
        [PixelFormat::Yuyv, PixelFormat::Rgb3, PixelFormat::Bgr3];

    /// The V4L2 FourCC.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Rgb3 => *b"RGB3",
            PixelFormat::Bgr3 => *b"BGR3",
        }
    }

    /// Bytes per pixel in a row.
    fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Yuyv => 2,
            PixelFormat::Rgb3 | PixelFormat::Bgr3 => 3,
        }
    }

    /// Converts one frame (`stride` bytes per row, at least `width` pixels' worth) to RGB.
    pub fn to_rgb(
        self,
        frame: &[u8],
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<RgbImage, String> {
        let row_bytes = width * self.bytes_per_pixel();
        let stride = stride.max(row_bytes);
        if width == 0 || height == 0 {
            return Err(format!("empty {width}×{height} frame"));
        }
        if self == PixelFormat::Yuyv && !width.is_multiple_of(2) {
            return Err(format!("YUYV needs an even width, got {width}"));
        }
        let needed = stride * (height - 1) + row_bytes;
        if frame.len() < needed {
            return Err(format!(
                "short frame: {} bytes for {width}×{height} {} (stride {stride}) needs {needed}",
                frame.len(),
                String::from_utf8_lossy(&self.fourcc())
            ));
        }
        let mut out = Vec::with_capacity(width * height * 3);
        for row in frame.chunks(stride).take(height) {
            let row = &row[..row_bytes];
            match self {
                PixelFormat::Rgb3 => out.extend_from_slice(row),
                PixelFormat::Bgr3 => {
                    for p in row.chunks_exact(3) {
                        out.extend_from_slice(&[p[2], p[1], p[0]]);
                    }
                }
                PixelFormat::Yuyv => {
                    for q in row.chunks_exact(4) {
                        let (u, v) = (q[1], q[3]);
                        out.extend_from_slice(&ycbcr_to_rgb(q[0], u, v));
                        out.extend_from_slice(&ycbcr_to_rgb(q[2], u, v));
                    }
                }
            }
        }
        RgbImage::new(width, height, out).map_err(|e| e.to_string())
    }
}

/// BT.601 limited-range Y′CbCr to RGB in 8.8 fixed point (Y′ 16–235, Cb/Cr 16–240).
fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = 298 * (y as i32 - 16);
    let d = cb as i32 - 128;
    let e = cr as i32 - 128;
    let clip = |x: i32| ((x + 128) >> 8).clamp(0, 255) as u8;
    [
        clip(c + 409 * e),
        clip(c - 100 * d - 208 * e),
        clip(c + 516 * d),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// BT.601 limited range in floating point, straight from the standard's matrix.
    fn reference(y: u8, cb: u8, cr: u8) -> [f64; 3] {
        let (y, cb, cr) = (
            (y as f64 - 16.0) * 255.0 / 219.0,
            (cb as f64 - 128.0) * 255.0 / 224.0,
            (cr as f64 - 128.0) * 255.0 / 224.0,
        );
        let (kr, kb) = (0.299, 0.114);
        let kg = 1.0 - kr - kb;
        let r = y + 2.0 * (1.0 - kr) * cr;
        let b = y + 2.0 * (1.0 - kb) * cb;
        let g = (y - kr * r - kb * b) / kg;
        [r, g, b].map(|x| x.clamp(0.0, 255.0))
    }

    #[test]
    fn yuyv_matches_the_bt601_matrix_within_one_level() {
        let mut worst: f64 = 0.0;
        for y in (16..=235).step_by(7) {
            for cb in (16..=240).step_by(8) {
                for cr in (16..=240).step_by(8) {
                    let got = ycbcr_to_rgb(y, cb, cr);
                    let want = reference(y, cb, cr);
                    for k in 0..3 {
                        worst = worst.max((got[k] as f64 - want[k]).abs());
                    }
                }
            }
        }
        assert!(worst <= 1.5, "off by {worst} levels");
        assert_eq!(ycbcr_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(ycbcr_to_rgb(235, 128, 128), [255, 255, 255]);
    }

    #[test]
    fn a_yuyv_frame_with_row_padding_converts_pixel_by_pixel() {
        // 4×2, stride 12 (4 bytes of padding per row): pixel pairs share their chroma.
        let rows: [[u8; 12]; 2] = [
            [16, 128, 235, 128, 81, 90, 81, 240, 9, 9, 9, 9],
            [145, 54, 145, 34, 41, 240, 41, 110, 9, 9, 9, 9],
        ];
        let frame: Vec<u8> = rows.concat();
        let img = PixelFormat::Yuyv.to_rgb(&frame, 4, 2, 12).unwrap();
        assert_eq!((img.width, img.height, img.data.len()), (4, 2, 24));
        let px = |i: usize| [img.data[3 * i], img.data[3 * i + 1], img.data[3 * i + 2]];
        assert_eq!(px(0), [0, 0, 0]);
        assert_eq!(px(1), [255, 255, 255]);
        assert_eq!(px(2), ycbcr_to_rgb(81, 90, 240));
        assert_eq!(px(3), ycbcr_to_rgb(81, 90, 240));
        let red = px(2);
        assert!(
            red[0] > 250 && red[1] < 5 && red[2] < 5,
            "BT.601 red: {red:?}"
        );
        assert_eq!(px(4), ycbcr_to_rgb(145, 54, 34));
        assert_eq!(px(7), ycbcr_to_rgb(41, 240, 110));
    }

    #[test]
    fn rgb_and_bgr_frames_are_packed_and_swapped() {
        let frame = [1, 2, 3, 4, 5, 6, 0, 7, 8, 9, 10, 11, 12, 0];
        let rgb = PixelFormat::Rgb3.to_rgb(&frame, 2, 2, 7).unwrap();
        assert_eq!(rgb.data, [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        let bgr = PixelFormat::Bgr3.to_rgb(&frame, 2, 2, 7).unwrap();
        assert_eq!(bgr.data, [3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
    }

    #[test]
    fn short_and_odd_frames_are_refused_by_what_is_wrong() {
        let e = PixelFormat::Yuyv.to_rgb(&[0; 10], 4, 2, 8).unwrap_err();
        assert!(e.contains("short frame") && e.contains("needs 16"), "{e}");
        let e = PixelFormat::Yuyv.to_rgb(&[0; 64], 3, 2, 8).unwrap_err();
        assert!(e.contains("even width"), "{e}");
    }
}
