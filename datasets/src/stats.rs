//! The per-feature statistics LeRobot's `stats.json` holds (`min`, `max`, `mean`, `std`,
//! `count`, and the quantiles `q01` … `q99`), computed exactly over every frame.
//!
//! Vectors keep every value (a dataset's states and actions are small next to its images);
//! images keep a 256-bin histogram per channel, from which the same statistics follow exactly,
//! in LeRobot's units (pixel / 255) and shape (`(3, 1, 1)`).

use serde_json::{Value, json};

/// The quantiles LeRobot stores, with their keys.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Statistics of a vector feature over frames.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VectorStats {
    /// Every frame's values, element by element (`values[i][frame]`).
    values: Vec<Vec<f64>>,
}

impl VectorStats {
    /// Empty statistics of a `dim`-wide feature.
    pub fn new(dim: usize) -> Self {
        Self {
            values: vec![Vec::new(); dim],
        }
    }

    /// Adds one frame's value (its width must be the feature's).
    pub fn push(&mut self, v: &[f64]) {
        debug_assert_eq!(v.len(), self.values.len());
        for (col, &x) in self.values.iter_mut().zip(v) {
            col.push(x);
        }
    }

    /// Adds every frame of `other`.
    pub fn extend(&mut self, other: &VectorStats) {
        for (col, o) in self.values.iter_mut().zip(&other.values) {
            col.extend_from_slice(o);
        }
    }

    /// Frames counted.
    pub fn count(&self) -> usize {
        self.values.first().map_or(0, Vec::len)
    }

    /// The statistics as `stats.json` writes them (None: no frame yet).
    pub fn to_json(&self) -> Option<Value> {
        if self.count() == 0 {
            return None;
        }
        let cols: Vec<Summary> = self.values.iter().map(|c| Summary::of(c)).collect();
        Some(summaries_json(&cols, self.count(), |x| json!(x)))
    }
}

/// Statistics of an RGB image feature over frames: a histogram per channel.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageStats {
    histogram: [[u64; 256]; 3],
    frames: usize,
}

impl Default for ImageStats {
    fn default() -> Self {
        Self {
            histogram: [[0; 256]; 3],
            frames: 0,
        }
    }
}

impl ImageStats {
    /// Adds one image's pixels (interleaved RGB).
    pub fn push(&mut self, rgb: &[u8]) {
        for px in rgb.chunks_exact(3) {
            for c in 0..3 {
                self.histogram[c][px[c] as usize] += 1;
            }
        }
        self.frames += 1;
    }

    /// Adds every image of `other`.
    pub fn extend(&mut self, other: &ImageStats) {
        for c in 0..3 {
            for (a, b) in self.histogram[c].iter_mut().zip(&other.histogram[c]) {
                *a += b;
            }
        }
        self.frames += other.frames;
    }

    /// Images counted.
    pub fn count(&self) -> usize {
        self.frames
    }

    /// The statistics as `stats.json` writes them: per channel, shape `(3, 1, 1)`, in pixel /
    /// 255 (None: no image yet).
    pub fn to_json(&self) -> Option<Value> {
        if self.frames == 0 {
            return None;
        }
        let cols: Vec<Summary> = self
            .histogram
            .iter()
            .map(|h| Summary::of_histogram(h).scaled(1.0 / 255.0))
            .collect();
        Some(summaries_json(&cols, self.frames, |x| json!([[x]])))
    }
}

/// One element's statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Summary {
    min: f64,
    max: f64,
    mean: f64,
    std: f64,
    quantiles: [f64; QUANTILES.len()],
}

impl Summary {
    /// Of a column of values. Quantiles as numpy's default (linear interpolation between the
    /// order statistics), the standard deviation of the population (numpy's `ddof = 0`).
    fn of(values: &[f64]) -> Self {
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len() as f64;
        let mean = sorted.iter().sum::<f64>() / n;
        let var = sorted.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let at = |k: usize| sorted[k];
        Self {
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            mean,
            std: var.sqrt(),
            quantiles: QUANTILES.map(|(_, q)| interpolated(sorted.len(), q, at)),
        }
    }

    /// Of the values a 256-bin histogram of 0…255 counts (exactly as [`Summary::of`] over them).
    fn of_histogram(h: &[u64; 256]) -> Self {
        let n: u64 = h.iter().sum();
        let mean = h
            .iter()
            .enumerate()
            .map(|(v, &c)| v as f64 * c as f64)
            .sum::<f64>()
            / n as f64;
        let var = h
            .iter()
            .enumerate()
            .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
            .sum::<f64>()
            / n as f64;
        // The k-th smallest value: the first bin whose running count exceeds k.
        let at = |k: usize| {
            let mut seen = 0u64;
            for (v, &c) in h.iter().enumerate() {
                seen += c;
                if seen > k as u64 {
                    return v as f64;
                }
            }
            255.0
        };
        Self {
            min: h.iter().position(|&c| c > 0).unwrap_or(0) as f64,
            max: h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64,
            mean,
            std: var.sqrt(),
            quantiles: QUANTILES.map(|(_, q)| interpolated(n as usize, q, at)),
        }
    }

    fn scaled(self, s: f64) -> Self {
        Self {
            min: self.min * s,
            max: self.max * s,
            mean: self.mean * s,
            std: self.std * s,
            quantiles: self.quantiles.map(|x| x * s),
        }
    }
}

/// numpy's `quantile(…, method="linear")` over `n` sorted values read through `at`.
fn interpolated(n: usize, q: f64, at: impl Fn(usize) -> f64) -> f64 {
    let pos = q * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let frac = pos - lo as f64;
    let (a, b) = (at(lo), at(hi));
    a + (b - a) * frac
}

fn summaries_json(cols: &[Summary], count: usize, wrap: impl Fn(f64) -> Value) -> Value {
    let field =
        |f: &dyn Fn(&Summary) -> f64| Value::Array(cols.iter().map(|c| wrap(f(c))).collect());
    let mut m = serde_json::Map::new();
    m.insert("min".into(), field(&|c| c.min));
    m.insert("max".into(), field(&|c| c.max));
    m.insert("mean".into(), field(&|c| c.mean));
    m.insert("std".into(), field(&|c| c.std));
    m.insert("count".into(), json!([count]));
    for (i, (key, _)) in QUANTILES.iter().enumerate() {
        m.insert((*key).into(), field(&|c| c.quantiles[i]));
    }
    Value::Object(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_statistics_are_numpys() {
        // numpy: x = [3, 1, 4, 1, 5, 9, 2, 6]; min 1, max 9, mean 3.875, std 2.57087…,
        // quantile(x, [.01, .1, .5, .9, .99]) = 1.0, 1.0, 3.5, 6.9, 8.79.
        let mut s = VectorStats::new(1);
        for x in [3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0] {
            s.push(&[x]);
        }
        let j = s.to_json().unwrap();
        let get = |k: &str| j[k][0].as_f64().unwrap();
        assert_eq!(get("min"), 1.0);
        assert_eq!(get("max"), 9.0);
        assert!((get("mean") - 3.875).abs() < 1e-12);
        assert!((get("std") - 2.570_870_475_150_392).abs() < 1e-9);
        assert!((get("q01") - 1.0).abs() < 1e-12);
        assert!((get("q10") - 1.0).abs() < 1e-12);
        assert!((get("q50") - 3.5).abs() < 1e-12);
        assert!((get("q90") - 6.9).abs() < 1e-12);
        assert!((get("q99") - 8.79).abs() < 1e-12);
        assert_eq!(j["count"][0], 8);
    }

    #[test]
    fn image_statistics_from_the_histogram_equal_those_of_the_pixels() {
        // Pixels whose channels run over different ranges; the histogram's statistics must
        // equal the direct ones over the same values (scaled by 1/255).
        let rgb: Vec<u8> = (0..999u32)
            .flat_map(|i| [(i * 7 % 256) as u8, (i % 13) as u8, 200 + (i % 3) as u8])
            .collect();
        let mut img = ImageStats::default();
        img.push(&rgb[..1500]);
        img.push(&rgb[1500..]);
        let j = img.to_json().unwrap();
        assert_eq!(j["count"][0], 2);
        for c in 0..3 {
            let col: Vec<f64> = rgb.chunks(3).map(|p| p[c] as f64 / 255.0).collect();
            let direct = Summary::of(&col);
            for (key, want) in [
                ("min", direct.min),
                ("max", direct.max),
                ("mean", direct.mean),
                ("std", direct.std),
                ("q01", direct.quantiles[0]),
                ("q50", direct.quantiles[2]),
                ("q99", direct.quantiles[4]),
            ] {
                let got = j[key][c][0][0].as_f64().unwrap();
                assert!(
                    (got - want).abs() < 1e-12,
                    "{key} of channel {c}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn merging_equals_counting_together() {
        let mut a = VectorStats::new(2);
        let mut b = VectorStats::new(2);
        let mut all = VectorStats::new(2);
        for i in 0..10 {
            let v = [i as f64, (i * i) as f64];
            if i < 4 {
                a.push(&v)
            } else {
                b.push(&v)
            }
            all.push(&v);
        }
        a.extend(&b);
        assert_eq!(a.to_json(), all.to_json());
        assert!(VectorStats::new(3).to_json().is_none());
    }
}
