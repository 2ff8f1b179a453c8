//! A single-layer LSTM (PyTorch's `nn.LSTM`, gates i, f, g, o, zero initial state) split into
//! its two products: the input projection `W_ih x + b_ih + b_hh`, which depends on one frame
//! alone, and the recurrence `W_hh h`. A window of the last T frames then costs one input
//! projection per new frame (the older frames' are kept with them) and T small recurrent
//! products, where running the LSTM over the window from scratch streams `W_ih` (4.5 MB at the
//! paper's size) T times per observation.

use crate::nn::kernels::packed::PackedMatrix;

/// The LSTM's weights, packed for batch-1 products.
#[derive(Debug, Clone)]
pub struct SplitLstm {
    /// `W_ih` by column ranges of the input (one per source: a camera's features, the joint
    /// features), so each part's product can run where its source is computed.
    w_ih: Vec<PackedMatrix>,
    parts: Vec<std::ops::Range<usize>>,
    w_hh: PackedMatrix,
    /// `b_ih + b_hh`.
    bias: Vec<f32>,
    hidden: usize,
}

impl SplitLstm {
    /// From `weight_ih_l0 [4H, I]`, `weight_hh_l0 [4H, H]`, `bias_ih_l0 [4H]`, `bias_hh_l0 [4H]`
    /// (row-major values).
    pub fn new(
        w_ih: &[f32],
        w_hh: &[f32],
        b_ih: &[f32],
        b_hh: &[f32],
        input: usize,
        hidden: usize,
    ) -> Self {
        Self::in_parts(w_ih, w_hh, b_ih, b_hh, &[input], hidden)
    }

    /// [`Self::new`] with the input in consecutive parts of the given widths, whose shares of
    /// the input projection are computed apart ([`Self::project_part`]) and summed in order
    /// ([`Self::combine`]).
    pub fn in_parts(
        w_ih: &[f32],
        w_hh: &[f32],
        b_ih: &[f32],
        b_hh: &[f32],
        widths: &[usize],
        hidden: usize,
    ) -> Self {
        let input: usize = widths.iter().sum();
        let four_h = 4 * hidden;
        assert_eq!(w_ih.len(), four_h * input, "lstm: weight_ih size");
        assert_eq!(w_hh.len(), four_h * hidden, "lstm: weight_hh size");
        assert!(
            b_ih.len() == four_h && b_hh.len() == four_h,
            "lstm: bias size"
        );
        let mut parts = Vec::with_capacity(widths.len());
        let mut start = 0;
        for &w in widths {
            parts.push(start..start + w);
            start += w;
        }
        let w_ih = parts
            .iter()
            .map(|r| {
                let cols: Vec<f32> = w_ih
                    .chunks_exact(input)
                    .flat_map(|row| &row[r.clone()])
                    .copied()
                    .collect();
                PackedMatrix::from_f32(&cols, four_h, r.len())
            })
            .collect();
        Self {
            w_ih,
            parts,
            w_hh: PackedMatrix::from_f32(w_hh, four_h, hidden),
            bias: b_ih.iter().zip(b_hh).map(|(a, b)| a + b).collect(),
            hidden,
        }
    }

    /// Input width.
    pub fn input(&self) -> usize {
        self.parts.last().map_or(0, |r| r.end)
    }

    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// One frame's input projection, `W_ih x + b_ih + b_hh` (4H): the parts' products summed
    /// in order, then the bias.
    pub fn project(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len(), self.input(), "lstm: input width");
        let partials: Vec<Vec<f32>> = (0..self.parts.len())
            .map(|k| self.project_part(k, &x[self.parts[k].clone()]))
            .collect();
        self.combine(&partials)
    }

    /// Part `k`'s share of the input projection, `W_ih[:, part k] · x_k`.
    pub fn project_part(&self, k: usize, x_k: &[f32]) -> Vec<f32> {
        assert_eq!(x_k.len(), self.parts[k].len(), "lstm: part {k} width");
        self.w_ih[k].matmul(x_k, 1)
    }

    /// The input projection from every part's share ([`Self::project_part`], in part order).
    pub fn combine(&self, partials: &[Vec<f32>]) -> Vec<f32> {
        assert_eq!(partials.len(), self.parts.len(), "lstm: parts");
        let mut z = partials[0].clone();
        for p in &partials[1..] {
            for (v, q) in z.iter_mut().zip(p) {
                *v += q;
            }
        }
        for (v, b) in z.iter_mut().zip(&self.bias) {
            *v += b;
        }
        z
    }

    /// The hidden states `h_1 … h_T` (T × H, row-major) over frames given by their input
    /// projections, oldest first, from `h_0 = c_0 = 0`.
    pub fn run(&self, projected: &[&[f32]]) -> Vec<f32> {
        let mut state = LstmState::zero(self.hidden);
        self.steps(projected, &mut state)
    }

    /// [`Self::run`] continued from `state` (which it advances): the hidden states of these
    /// steps. Running a window in two parts gives the same values as running it whole.
    pub fn steps(&self, projected: &[&[f32]], state: &mut LstmState) -> Vec<f32> {
        let hd = self.hidden;
        assert!(
            state.h.len() == hd && state.c.len() == hd,
            "lstm: state width"
        );
        let (h, c) = (&mut state.h, &mut state.c);
        let mut out = Vec::with_capacity(projected.len() * hd);
        for zin in projected {
            assert_eq!(zin.len(), 4 * hd, "lstm: projection width");
            let zr = self.w_hh.matmul(h, 1);
            for u in 0..hd {
                let gate = |g: usize| zin[g * hd + u] + zr[g * hd + u];
                let i = sigmoid(gate(0));
                let f = sigmoid(gate(1));
                let g = gate(2).tanh();
                let o = sigmoid(gate(3));
                c[u] = f * c[u] + i * g;
                h[u] = o * c[u].tanh();
            }
            out.extend_from_slice(h);
        }
        out
    }
}

/// The recurrent state `(h, c)` between steps.
#[derive(Debug, Clone, PartialEq)]
pub struct LstmState {
    /// Hidden state.
    pub h: Vec<f32>,
    /// Cell state.
    pub c: Vec<f32>,
}

impl LstmState {
    /// `h = c = 0`, the state before a window's first frame.
    pub fn zero(hidden: usize) -> Self {
        Self {
            h: vec![0.0; hidden],
            c: vec![0.0; hidden],
        }
    }
}

/// The logistic function.
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};
    use candle_nn::rnn::{LSTM, LSTMConfig, RNN};

    #[test]
    fn split_products_match_candles_lstm_over_a_window() {
        let (input, hidden, steps) = (11, 6, 7);
        let vals = |n: usize, salt: usize| -> Vec<f32> {
            (0..n)
                .map(|i| ((i * 7919 + salt) % 1000) as f32 / 700.0 - 0.7)
                .collect()
        };
        let (w_ih, w_hh) = (vals(4 * hidden * input, 1), vals(4 * hidden * hidden, 2));
        let (b_ih, b_hh) = (vals(4 * hidden, 3), vals(4 * hidden, 4));
        let ours = SplitLstm::new(&w_ih, &w_hh, &b_ih, &b_hh, input, hidden);
        assert_eq!((ours.input(), ours.hidden()), (input, hidden));
        let dev = Device::Cpu;
        let t = |v: &[f32], s: &[usize]| Tensor::from_slice(v, s, &dev).unwrap();
        let map = std::collections::HashMap::from([
            ("weight_ih_l0".to_string(), t(&w_ih, &[4 * hidden, input])),
            ("weight_hh_l0".to_string(), t(&w_hh, &[4 * hidden, hidden])),
            ("bias_ih_l0".to_string(), t(&b_ih, &[4 * hidden])),
            ("bias_hh_l0".to_string(), t(&b_hh, &[4 * hidden])),
        ]);
        let vb = candle_nn::VarBuilder::from_tensors(map, candle_core::DType::F32, &dev);
        let reference = LSTM::new(input, hidden, LSTMConfig::default(), vb).unwrap();
        let xs = vals(steps * input, 5);
        let seq = reference
            .seq(&t(&xs, &[1, steps, input]))
            .and_then(|s| reference.states_to_tensor(&s))
            .unwrap();
        let want = seq.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let projected: Vec<Vec<f32>> = xs.chunks(input).map(|x| ours.project(x)).collect();
        let refs: Vec<&[f32]> = projected.iter().map(Vec::as_slice).collect();
        let got = ours.run(&refs);
        assert_eq!(got.len(), want.len());
        // The input in parts: each part's share computed apart and combined is the projection
        // of the parts' matrix, and within rounding of the whole one.
        let split = SplitLstm::in_parts(&w_ih, &w_hh, &b_ih, &b_hh, &[4, 5, 2], hidden);
        let x = &xs[..input];
        let shares: Vec<Vec<f32>> = [0..4, 4..9, 9..11]
            .into_iter()
            .enumerate()
            .map(|(k, r)| split.project_part(k, &x[r]))
            .collect();
        assert_eq!(split.combine(&shares), split.project(x));
        for (a, b) in split.project(x).iter().zip(ours.project(x)) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        // In two parts, the state carried over: the same values.
        let mut state = LstmState::zero(hidden);
        let mut parts = ours.steps(&refs[..3], &mut state);
        parts.extend(ours.steps(&refs[3..], &mut state));
        assert_eq!(parts, got);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        // A later window reuses the projections of the frames it shares.
        let later = ours.run(&refs[2..]);
        let fresh: Vec<Vec<f32>> = xs[2 * input..]
            .chunks(input)
            .map(|x| ours.project(x))
            .collect();
        let fresh_refs: Vec<&[f32]> = fresh.iter().map(Vec::as_slice).collect();
        assert_eq!(later, ours.run(&fresh_refs));
    }
}
