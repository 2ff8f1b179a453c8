//! Camera frames and their preparation for the encoders: OpenCV-compatible bilinear resize
//! (`cv2.resize`, `INTER_LINEAR`, the scalar fixed-point path), normalisation and the center crop
//! torchvision's `center_crop` takes.

use candle_core::{Device, Tensor};

use crate::error::{ModelError, Result};
use crate::normalize::ImageNorm;

/// An RGB image, 8 bits per channel, rows top to bottom, pixels interleaved (HWC).
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `height · width · 3` bytes.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// An image from its bytes; fails when the length does not match the size.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != width * height * 3 || width == 0 || height == 0 {
            return Err(ModelError::Input {
                name: "image".into(),
                what: format!(
                    "{} bytes for a {width}×{height} RGB image (needs {})",
                    data.len(),
                    width * height * 3
                ),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Bilinear resize to `width`×`height` as `cv2.resize(…, INTER_LINEAR)` computes it (11-bit
    /// fixed-point weights, half-pixel centres, edge clamping). An exact 4× reduction averages
    /// the 2×2 pixels around each sample point with rounding, `(a + b + c + d + 2) >> 2`.
    pub fn resize_linear(&self, width: usize, height: usize) -> Self {
        if width == self.width && height == self.height {
            return self.clone();
        }
        let taps = |dst: usize, src: usize| -> Vec<(usize, usize, i32, i32)> {
            let scale = src as f64 / dst as f64;
            (0..dst)
                .map(|d| {
                    let f = (d as f64 + 0.5) * scale - 0.5;
                    let mut s = f.floor() as isize;
                    let mut frac = (f - s as f64) as f32;
                    if s < 0 {
                        s = 0;
                        frac = 0.0;
                    }
                    if s as usize >= src - 1 {
                        s = src as isize - 1;
                        frac = 0.0;
                    }
                    let w1 = (frac * 2048.0).round() as i32;
                    let s = s as usize;
                    (s, (s + 1).min(src - 1), 2048 - w1, w1)
                })
                .collect()
        };
        let xs = taps(width, self.width);
        let ys = taps(height, self.height);
        let row = |y: usize| -> Vec<i32> {
            let r = &self.data[y * self.width * 3..(y + 1) * self.width * 3];
            let mut out = vec![0i32; width * 3];
            for (dx, (s0, s1, a0, a1)) in xs.iter().enumerate() {
                for c in 0..3 {
                    out[dx * 3 + c] = r[s0 * 3 + c] as i32 * a0 + r[s1 * 3 + c] as i32 * a1;
                }
            }
            out
        };
        let mut data = vec![0u8; width * height * 3];
        for (dy, (s0, s1, b0, b1)) in ys.iter().enumerate() {
            let (r0, r1) = (row(*s0), row(*s1));
            for i in 0..width * 3 {
                let v = (r0[i] as i64 * *b0 as i64 + r1[i] as i64 * *b1 as i64 + (1 << 21)) >> 22;
                data[dy * width * 3 + i] = v.clamp(0, 255) as u8;
            }
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// What a network sees of this frame: resized to `size` (width, height) when it has
    /// another size, then center-cropped to `crop_hw` (height, width) as torchvision does.
    pub fn view(&self, size: (usize, usize), crop_hw: (usize, usize)) -> Result<RgbImage> {
        let img = self.resize_linear(size.0, size.1);
        let (ch, cw) = crop_hw;
        if ch > img.height || cw > img.width {
            return Err(ModelError::Input {
                name: "image".into(),
                what: format!(
                    "crop {cw}×{ch} is larger than the {}×{} image",
                    img.width, img.height
                ),
            });
        }
        // torchvision center_crop: top = round((H − ch)/2), left = round((W − cw)/2)
        // (Python's round, half to even).
        let top = round_half_even((img.height - ch) as f64 / 2.0);
        let left = round_half_even((img.width - cw) as f64 / 2.0);
        let mut data = Vec::with_capacity(3 * ch * cw);
        for y in 0..ch {
            let row = ((top + y) * img.width + left) * 3;
            data.extend_from_slice(&img.data[row..row + 3 * cw]);
        }
        Ok(RgbImage {
            width: cw,
            height: ch,
            data,
        })
    }

    /// The normalised `(1, 3, crop_h, crop_w)` tensor of [`RgbImage::view`].
    pub fn to_tensor(
        &self,
        size: (usize, usize),
        crop_hw: (usize, usize),
        norm: &ImageNorm,
    ) -> Result<Tensor> {
        self.view(size, crop_hw)?.normalised_tensor(norm)
    }

    /// This image as it is (already a view), normalised, as a `(1, 3, height, width)` tensor.
    pub fn normalised_tensor(&self, norm: &ImageNorm) -> Result<Tensor> {
        let (ch, cw) = (self.height, self.width);
        let mut out = vec![0f32; 3 * ch * cw];
        for c in 0..3 {
            for y in 0..ch {
                let src = &self.data[y * cw * 3..];
                let dst = &mut out[(c * ch + y) * cw..(c * ch + y + 1) * cw];
                for (x, d) in dst.iter_mut().enumerate() {
                    *d = norm.apply(src[x * 3 + c], c);
                }
            }
        }
        Ok(Tensor::from_vec(out, (1, 3, ch, cw), &Device::Cpu)?)
    }
}

fn round_half_even(x: f64) -> usize {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && (r as i64) % 2 != 0 {
        (r - 1.0) as usize
    } else {
        r as usize
    }
}
