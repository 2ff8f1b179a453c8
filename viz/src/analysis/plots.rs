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

/// Bar colours of the series in [`rates_png`] (one per policy, in column order).
const SERIES_COLOURS: [Rgb; 6] = [
    (120, 160, 210),
    (230, 170, 70),
    (110, 180, 120),
    (210, 80, 70),
    (150, 110, 190),
    (140, 140, 140),
];
/// Light grid lines at quarters of the rate axis.
const GRID: Rgb = (225, 225, 225);

/// One bar of [`rates_png`]: a rate in [0, 1] with its interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateBar {
    /// The rate.
    pub rate: f64,
    /// Interval low end.
    pub low: f64,
    /// Interval high end.
    pub high: f64,
}

/// Writes grouped success rates: one group per row of `groups` from left to right (materials,
/// then the average), one bar per series in [`SERIES_COLOURS`] order with whiskers over its
/// interval, the rate axis from 0 to 1 with grid lines at quarters; `references` (one per
/// series, optional) draws a black tick across the last group's bars (a published average).
pub fn rates_png(
    path: &Path,
    groups: &[Vec<Option<RateBar>>],
    references: &[Option<f64>],
) -> Result<(), VizError> {
    let mut c = Canvas::new();
    for q in 1..=4 {
        let y = scale(q as f64 / 4.0, 0.0, 1.0, HEIGHT, true);
        c.rect(MARGIN as i64, y, (WIDTH - MARGIN) as i64, y + 1, GRID);
    }
    let base = scale(0.0, 0.0, 1.0, HEIGHT, true);
    c.rect(MARGIN as i64, base, (WIDTH - MARGIN) as i64, base + 1, AXIS);
    let n = groups.len().max(1) as i64;
    let slot = (WIDTH - 2 * MARGIN) as i64 / n;
    for (g, bars) in groups.iter().enumerate() {
        let series = bars.len().max(1) as i64;
        let width = (slot * 3 / 4 / series).max(2);
        let x_start = MARGIN as i64 + g as i64 * slot + slot / 8;
        for (i, bar) in bars.iter().enumerate() {
            let x0 = x_start + i as i64 * width;
            let x1 = x0 + width - 1;
            let xm = (x0 + x1) / 2;
            if let Some(b) = bar {
                let y = scale(b.rate.clamp(0.0, 1.0), 0.0, 1.0, HEIGHT, true);
                // A zero rate still shows as a sliver, so that a bar exists.
                c.rect(
                    x0,
                    y.min(base - 2),
                    x1,
                    base,
                    SERIES_COLOURS[i % SERIES_COLOURS.len()],
                );
                let hi = scale(b.high.clamp(0.0, 1.0), 0.0, 1.0, HEIGHT, true);
                let lo = scale(b.low.clamp(0.0, 1.0), 0.0, 1.0, HEIGHT, true);
                c.rect(xm, hi, xm + 1, lo + 1, INK);
                c.rect(xm - 3, hi, xm + 4, hi + 1, INK);
                c.rect(xm - 3, lo, xm + 4, lo + 1, INK);
            }
            if g + 1 == groups.len()
                && let Some(Some(r)) = references.get(i)
            {
                let y = scale(r.clamp(0.0, 1.0), 0.0, 1.0, HEIGHT, true);
                c.rect(x0 - 1, y - 1, x1 + 2, y + 2, (0, 0, 0));
            }
        }
    }
    for i in 0..groups.first().map_or(0, Vec::len) {
        let x = 8 + 16 * i as i64;
        c.rect(x, 8, x + 12, 20, SERIES_COLOURS[i % SERIES_COLOURS.len()]);
    }
    c.write(path)
}

#[cfg(test)]
mod rate_tests {
    use super::*;

    #[test]
    fn rate_bars_reach_their_rate_and_the_reference_tick_is_black() {
        let dir = std::env::temp_dir().join(format!("dlo-rates-png-{}", std::process::id()));
        let path = dir.join("rates.png");
        let bar = |r: f64| {
            Some(RateBar {
                rate: r,
                low: r * 0.5,
                high: (r * 1.5).min(1.0),
            })
        };
        rates_png(
            &path,
            &[vec![bar(0.5), None], vec![bar(1.0), bar(0.25)]],
            &[Some(0.75), None],
        )
        .unwrap();
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        reader.next_frame(&mut buf).unwrap();
        let at = |x: i64, y: i64| {
            let i = 3 * (y as usize * WIDTH + x as usize);
            (buf[i], buf[i + 1], buf[i + 2])
        };
        let slot = (WIDTH - 2 * MARGIN) as i64 / 2;
        let width = slot * 3 / 4 / 2;
        // Group 0, series 0 at 0.5: coloured just under the half line, background above its top
        // whisker (0.75).
        let x = MARGIN as i64 + slot / 8 + 2;
        let half = scale(0.5, 0.0, 1.0, HEIGHT, true);
        assert_eq!(at(x, half + 3), SERIES_COLOURS[0]);
        assert_eq!(at(x, scale(0.8, 0.0, 1.0, HEIGHT, true)), BACKGROUND);
        // Group 1, series 0: the reference tick at 0.75 across the full bar.
        let x = MARGIN as i64 + slot + slot / 8 + 2;
        assert_eq!(at(x, scale(0.75, 0.0, 1.0, HEIGHT, true)), (0, 0, 0));
        // Group 1, series 1 at 0.25.
        let x = MARGIN as i64 + slot + slot / 8 + width + 2;
        assert_eq!(at(x, scale(0.2, 0.0, 1.0, HEIGHT, true)), SERIES_COLOURS[1]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
