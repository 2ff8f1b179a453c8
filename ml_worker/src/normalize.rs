//! The normalisations each checkpoint format defines (`docs/policy.md` §3),
//! computed in f64 and cast to f32 as the reference does.

/// A per-dimension normalisation of a low-dimensional vector (state or action).
#[derive(Debug, Clone, PartialEq)]
pub enum Normalizer {
    /// RoboManipBaselines `limits` to [−1, 1]: `2(x − min)/range − 1`, `range` already clipped to
    /// ≥ 1e-3 by the trainer (and clipped again here).
    Limits {
        /// Per-dimension minimum.
        min: Vec<f64>,
        /// Per-dimension range (max − min, clipped to [1e-3, 1e10]).
        range: Vec<f64>,
    },
    /// Old RoboManipBaselines checkpoints: `(x − mean)/std`.
    Gaussian {
        /// Mean.
        mean: Vec<f64>,
        /// Standard deviation (clipped to ≥ 1e-3).
        std: Vec<f64>,
    },
    /// LeRobot `MIN_MAX`: `2(x − min)/d − 1` with `d = max − min`, or 1e-8 where that is 0.
    MinMax {
        /// Minimum.
        min: Vec<f64>,
        /// Maximum.
        max: Vec<f64>,
    },
    /// LeRobot `MEAN_STD`: `(x − mean)/(std + 1e-8)`.
    MeanStd {
        /// Mean.
        mean: Vec<f64>,
        /// Standard deviation.
        std: Vec<f64>,
    },
    /// No normalisation (probability and one-hot inputs).
    Identity,
}

impl Normalizer {
    /// The RoboManipBaselines limits normaliser from its stored `min` and `range`.
    pub fn limits(min: Vec<f64>, range: Vec<f64>) -> Self {
        let range = range.into_iter().map(|r| r.clamp(1e-3, 1e10)).collect();
        Self::Limits { min, range }
    }

    /// Dimensions (None for the identity).
    pub fn dim(&self) -> Option<usize> {
        match self {
            Self::Limits { min, .. } | Self::MinMax { min, .. } => Some(min.len()),
            Self::Gaussian { mean, .. } | Self::MeanStd { mean, .. } => Some(mean.len()),
            Self::Identity => None,
        }
    }

    /// A high value dimension `i` took in the training data, from the statistics: the maximum
    /// where they keep one, else mean + std. None for the identity or past the width.
    pub fn typical_high(&self, i: usize) -> Option<f64> {
        match self {
            Self::Limits { min, range } => Some(min.get(i)? + range.get(i)?),
            Self::MinMax { max, .. } => max.get(i).copied(),
            Self::Gaussian { mean, std } | Self::MeanStd { mean, std } => {
                Some(mean.get(i)? + std.get(i)?)
            }
            Self::Identity => None,
        }
    }

    /// The columns whose min–max range is below `below` (LeRobot's `MIN_MAX` only), with their
    /// range: a measured value off the training data's by more than that range reaches the
    /// network scaled by 2/range.
    pub fn narrow_columns(&self, below: f64) -> Vec<(usize, f64)> {
        match self {
            Self::MinMax { min, max } => min
                .iter()
                .zip(max)
                .map(|(lo, hi)| hi - lo)
                .enumerate()
                .filter(|(_, d)| *d < below)
                .collect(),
            _ => vec![],
        }
    }

    /// Normalises `x` (f64 math, f32 result).
    pub fn normalize(&self, x: &[f64]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, v)| {
                (match self {
                    Self::Limits { min, range } => 2.0 * (v - min[i]) / range[i] - 1.0,
                    Self::Gaussian { mean, std } => (v - mean[i]) / std[i].max(1e-3),
                    Self::MinMax { min, max } => {
                        let d = max[i] - min[i];
                        let d = if d == 0.0 { 1e-8 } else { d };
                        2.0 * (v - min[i]) / d - 1.0
                    }
                    Self::MeanStd { mean, std } => (v - mean[i]) / (std[i] + 1e-8),
                    Self::Identity => *v,
                }) as f32
            })
            .collect()
    }

    /// Maps network output `y` back to physical units (f32 widened to f64 first).
    pub fn denormalize(&self, y: &[f32]) -> Vec<f64> {
        y.iter()
            .enumerate()
            .map(|(i, v)| {
                let v = *v as f64;
                match self {
                    Self::Limits { min, range } => range[i] / 2.0 * (v + 1.0) + min[i],
                    Self::Gaussian { mean, std } => std[i].max(1e-3) * v + mean[i],
                    Self::MinMax { min, max } => (v + 1.0) / 2.0 * (max[i] - min[i]) + min[i],
                    Self::MeanStd { mean, std } => v * std[i] + mean[i],
                    Self::Identity => v,
                }
            })
            .collect()
    }
}

/// How camera pixels become network input.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageNorm {
    /// RoboManipBaselines: `x/255·2 − 1`.
    MinusOneToOne,
    /// `x/255` then per-channel `(x − mean)/(std + eps)` (LeRobot MEAN_STD with eps 1e-8;
    /// ImageNet statistics for pretrained backbones with eps 0).
    MeanStd {
        /// Per-channel mean (R, G, B) on [0, 1].
        mean: [f32; 3],
        /// Per-channel standard deviation.
        std: [f32; 3],
        /// Added to the standard deviation.
        eps: f32,
    },
}

impl ImageNorm {
    /// Plain `x/255` (RoboManipBaselines before 2025-04-03).
    pub const ZERO_ONE: Self = Self::MeanStd {
        mean: [0.0; 3],
        std: [1.0; 3],
        eps: 0.0,
    };

    /// ImageNet statistics (torchvision's pretrained backbones).
    pub const IMAGENET: Self = Self::MeanStd {
        mean: [0.485, 0.456, 0.406],
        std: [0.229, 0.224, 0.225],
        eps: 0.0,
    };

    /// One channel value of a u8 pixel, normalised.
    pub fn apply(&self, value: u8, channel: usize) -> f32 {
        match self {
            Self::MinusOneToOne => value as f32 / 255.0 * 2.0 - 1.0,
            Self::MeanStd { mean, std, eps } => {
                (value as f32 / 255.0 - mean[channel]) / (std[channel] + eps)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_max_columns_that_hardly_varied_are_named_with_their_range() {
        // A joint held at −π/2: six f32 steps between its smallest and largest recorded value.
        let held = -std::f64::consts::FRAC_PI_2;
        let n = Normalizer::MinMax {
            min: vec![0.0, held - 4e-7, 2.0],
            max: vec![1.0, held + 3e-7, 2.0],
        };
        let narrow = n.narrow_columns(1e-4);
        assert_eq!(
            narrow.iter().map(|(i, _)| *i).collect::<Vec<_>>(),
            vec![1, 2]
        );
        assert!((narrow[0].1 - 7e-7).abs() < 1e-9);
        assert_eq!(narrow[1].1, 0.0);
        // Why it matters: 1 mrad off the narrow column is a huge input.
        assert!(n.normalize(&[0.5, held + 1e-3, 2.0])[1] > 1000.0);
        assert!(
            Normalizer::limits(vec![0.0], vec![0.0])
                .narrow_columns(1e-4)
                .is_empty()
        );
    }
}
