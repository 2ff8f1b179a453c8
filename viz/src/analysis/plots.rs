//! PNG pictures of the two analyses that read better as a picture than as a table, for reports
//! and for people without the Rerun viewer: the PCA of the pooled features (one dot per sample in
//! its material's colour, the same colours as the `pca/by_material` Rerun view, axes through the
//! origin; swatches at the top left in material order) and the boundary groups (a bar per group
//! at its mean with ± one standard error, still / within / switched from left to right). The
//! text that goes with them (scales, names, numbers) is in the report; these carry no text.

use std::path::Path;

use crate::analysis::MATERIAL_COLOURS;
use crate::analysis::boundaries::BoundaryReport;
use crate::sink::VizError;

/// Picture size, pixels.
const WIDTH: usize = 640;
/// Picture height, pixels.
const HEIGHT: usize = 480;
/// Free border, pixels.
const MARGIN: usize = 40;

type Rgb = (u8, u8, u8);

const BACKGROUND: Rgb = (255, 255, 255);
const AXIS: Rgb = (120, 120, 120);
const INK: Rgb = (40, 40, 40);
/// Bar colours: still, within, switched.
const GROUP_COLOURS: [Rgb; 3] = [(120, 160, 210), (230, 170, 70), (210, 80, 70)];

/// An RGB raster.
struct Canvas {
    rgb: Vec<u8>,
}

impl Canvas {
    fn new() -> Self {
        let mut rgb = Vec::with_capacity(WIDTH * HEIGHT * 3);
        for _ in 0..WIDTH * HEIGHT {
            rgb.extend_from_slice(&[BACKGROUND.0, BACKGROUND.1, BACKGROUND.2]);
        }
        Self { rgb }
    }

    /// Fills `[x0, x1) × [y0, y1)`, clipped to the picture.
    fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        let clip = |v: i64, hi: usize| v.clamp(0, hi as i64) as usize;
        for y in clip(y0, HEIGHT)..clip(y1, HEIGHT) {
            for x in clip(x0, WIDTH)..clip(x1, WIDTH) {
                let i = 3 * (y * WIDTH + x);
                self.rgb[i..i + 3].copy_from_slice(&[c.0, c.1, c.2]);
            }
        }
    }

    fn write(&self, path: &Path) -> Result<(), VizError> {
        let err = |what: String| VizError::File {
            path: path.to_path_buf(),
            what,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
        }
        let file = std::fs::File::create(path).map_err(|e| err(e.to_string()))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), WIDTH as u32, HEIGHT as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| err(e.to_string()))?;
        w.write_image_data(&self.rgb)
            .map_err(|e| err(e.to_string()))?;
        w.finish().map_err(|e| err(e.to_string()))
    }
}

/// Maps `[lo, hi]` onto the pixels between the margins (`flip`: larger values higher up).
fn scale(v: f64, lo: f64, hi: f64, pixels: usize, flip: bool) -> i64 {
    let span = (hi - lo).max(1e-12);
    let k = (v - lo) / span;
    let k = if flip { 1.0 - k } else { k };
    (MARGIN as f64 + k * (pixels - 2 * MARGIN) as f64).round() as i64
}

/// The material colour of label `m`.
fn material_colour(m: usize) -> Rgb {
    MATERIAL_COLOURS[m.min(MATERIAL_COLOURS.len() - 1)]
}

/// Writes the PCA scatter of `points` with their material `labels` (`materials` swatches).
pub fn pca_png(
    path: &Path,
    points: &[[f64; 2]],
    labels: &[usize],
    materials: usize,
) -> Result<(), VizError> {
    let mut c = Canvas::new();
    let bound = |i: usize| {
        points
            .iter()
            .map(|p| p[i].abs())
            .fold(0.0, f64::max)
            .max(1e-9)
            * 1.05
    };
    let (bx, by) = (bound(0), bound(1));
    let (ox, oy) = (
        scale(0.0, -bx, bx, WIDTH, false),
        scale(0.0, -by, by, HEIGHT, true),
    );
    c.rect(MARGIN as i64, oy, (WIDTH - MARGIN) as i64, oy + 1, AXIS);
    c.rect(ox, MARGIN as i64, ox + 1, (HEIGHT - MARGIN) as i64, AXIS);
    for (p, m) in points.iter().zip(labels) {
        let (x, y) = (
            scale(p[0], -bx, bx, WIDTH, false),
            scale(p[1], -by, by, HEIGHT, true),
        );
        c.rect(x - 2, y - 2, x + 3, y + 3, material_colour(*m));
    }
    for m in 0..materials {
        let x = 8 + 16 * m as i64;
        c.rect(x, 8, x + 12, 20, material_colour(m));
    }
    c.write(path)
}

/// Writes the boundary groups: a bar per group at its mean, whiskers at ± one standard error.
pub fn boundaries_png(path: &Path, r: &BoundaryReport) -> Result<(), VizError> {
    let mut c = Canvas::new();
    let groups = [r.still, r.within, r.switched];
    let top = groups
        .iter()
        .map(|g| g.mean + g.standard_error)
        .fold(0.0, f64::max)
        .max(1e-9)
        * 1.1;
    let base = scale(0.0, 0.0, top, HEIGHT, true);
    c.rect(MARGIN as i64, base, (WIDTH - MARGIN) as i64, base + 1, AXIS);
    let slot = (WIDTH - 2 * MARGIN) as i64 / 3;
    for (i, g) in groups.iter().enumerate() {
        if g.n == 0 {
            continue;
        }
        let x0 = MARGIN as i64 + i as i64 * slot + slot / 4;
        let x1 = x0 + slot / 2;
        let y = scale(g.mean, 0.0, top, HEIGHT, true);
        c.rect(x0, y, x1, base, GROUP_COLOURS[i]);
        let xm = (x0 + x1) / 2;
        let hi = scale(g.mean + g.standard_error, 0.0, top, HEIGHT, true);
        let lo = scale((g.mean - g.standard_error).max(0.0), 0.0, top, HEIGHT, true);
        c.rect(xm, hi, xm + 2, lo + 1, INK);
        c.rect(xm - 8, hi, xm + 10, hi + 2, INK);
        c.rect(xm - 8, lo - 1, xm + 10, lo + 1, INK);
    }
    c.write(path)
}
