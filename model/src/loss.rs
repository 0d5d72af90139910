//! Losses: score binary cross-entropy, the mask cross-entropy against the given mask, and the
//! robust set loss (Pathak et al. 2018): the mask target is a latent X̂ chosen near the
//! network's own prediction subject to IoU(X̂, M) ≥ b, then plain cross-entropy against X̂.
//!
//! The latent target search ([`latent_target`]) runs on CPU data per batch element. With `q`
//! the foreground logit of a pixel, a bias `a` added inside the noisy mask M and a bias `c`
//! subtracted outside it, X̂(a, c) = [q + a·M − c·(1 − M) > 0]. Raising `a` only adds pixels of
//! M to X̂ (the intersection grows, the union does not), raising `c` only removes pixels
//! outside M (the union shrinks, the intersection does not), so IoU(X̂(a, c), M) never
//! decreases in either bias. Both biases live on the grid {0, δ, …, Rδ} (δ = step, R =
//! rounds). Round r examines the pairs with max(a, c) = rδ; the search stops at the first
//! round with a pair meeting IoU ≥ b and takes, among those pairs, the one that moves least
//! away from the prediction (the smallest sum of |q| over the pixels it flips, i.e. the
//! smallest increase of −Σ log q(x̂)). If no pair within R rounds reaches b, the target is
//! X̂(Rδ, Rδ), the best IoU the budget allows (the slack ξ of the paper's objective).
//! b ≥ 1 returns M itself, so `--rsl-iou 1` is ordinary cross-entropy.
//!
//! Each element's search sorts nothing: one pass buckets its pixels by the grid step at which
//! they flip, prefix sums give the IoU and the cost of every grid pair, so a 56×56 mask costs
//! O(M² + R²).

use burn::tensor::Tensor;
use burn::tensor::activation::log_sigmoid;
use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// Parameters of the robust set loss search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RslParams {
    /// Required IoU b between the latent target and the noisy mask (paper default 0.75).
    pub iou: f64,
    /// Bias grid step δ in logits (default 0.1).
    pub step: f32,
    /// Maximum number of rounds R (default 25).
    pub rounds: usize,
}

impl Default for RslParams {
    fn default() -> Self {
        Self {
            iou: 0.75,
            step: 0.1,
            rounds: 25,
        }
    }
}

impl RslParams {
    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), ModelError> {
        if !(self.iou.is_finite() && self.iou > 0.0) {
            return Err(ModelError::Config(format!(
                "rsl iou must be in (0, 1], got {}",
                self.iou
            )));
        }
        if !(self.step.is_finite() && self.step > 0.0) {
            return Err(ModelError::Config(format!(
                "rsl step must be positive, got {}",
                self.step
            )));
        }
        Ok(())
    }
}

/// The mask loss used for training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum MaskLoss {
    /// Per-pixel binary cross-entropy against the given (possibly noisy) mask.
    Ce,
    /// Robust set loss: cross-entropy against the latent target of [`latent_target`].
    Rsl(RslParams),
}

impl MaskLoss {
    /// `ce`, or `rsl` with the default [`RslParams`] (the names the command lines take).
    pub fn from_name(name: &str) -> Result<MaskLoss, ModelError> {
        match name {
            "rsl" => Ok(MaskLoss::Rsl(RslParams::default())),
            "ce" => Ok(MaskLoss::Ce),
            other => Err(ModelError::Config(format!(
                "mask loss must be rsl or ce, not {other:?}"
            ))),
        }
    }
}

/// What one latent-target search found.
#[derive(Debug, Clone, PartialEq)]
pub struct LatentTarget {
    /// The target X̂, 0/1 per pixel.
    pub target: Vec<u8>,
    /// Bias added inside the mask.
    pub inside: f32,
    /// Bias subtracted outside the mask.
    pub outside: f32,
    /// IoU(X̂, M).
    pub iou: f64,
    /// Whether the IoU constraint was met.
    pub satisfied: bool,
}

/// IoU of two 0/1 masks of equal length; 1 when both are empty (identical).
pub fn iou(a: &[u8], b: &[u8]) -> f64 {
    let (mut inter, mut union) = (0u64, 0u64);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x != 0, y != 0);
        inter += u64::from(x && y);
        union += u64::from(x || y);
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

/// X̂(a, c) for one element: the exact expression the search's counts are defined by.
fn shifted(logits: &[f32], mask: &[u8], a: f32, c: f32) -> Vec<u8> {
    logits
        .iter()
        .zip(mask)
        .map(|(&q, &m)| {
            let v = if m != 0 { q + a } else { q - c };
            u8::from(v > 0.0)
        })
        .collect()
}

/// The latent target for one element: `logits` are foreground logits, `mask` the noisy 0/1
/// mask of the same length. Reads only these two slices.
pub fn latent_target(logits: &[f32], mask: &[u8], params: &RslParams) -> LatentTarget {
    let mask01: Vec<u8> = mask.iter().map(|&m| u8::from(m != 0)).collect();
    let area = mask01.iter().filter(|&&m| m != 0).count() as u64;
    if params.iou >= 1.0 || area == 0 {
        // b = 1 admits only X̂ = M; an empty mask has no object to be robust about.
        return LatentTarget {
            target: mask01,
            inside: 0.0,
            outside: 0.0,
            iou: 1.0,
            satisfied: true,
        };
    }
    let r = params.rounds;
    let step = params.step;
    let bias = |i: usize| i as f32 * step;
    // in_gain[i]: pixels of M that are background at bias (i-1)δ but foreground at iδ
    // (in_gain[0]: foreground already); in_cost[i]: their Σ|q|. out_drop[j] likewise for
    // pixels outside M that stop being foreground at jδ. Index r+1 collects "never".
    let mut in_gain = vec![0u64; r + 2];
    let mut in_cost = vec![0f64; r + 2];
    let mut out_drop = vec![0u64; r + 2];
    let mut out_cost = vec![0f64; r + 2];
    for (&q, &m) in logits.iter().zip(&mask01) {
        if m != 0 {
            // The smallest i with q + iδ > 0, checked with the same float expression as
            // `shifted` so the counts agree with the materialised target exactly.
            let i = flip_index(|i| q + bias(i) > 0.0, q, step, r, true);
            in_gain[i] += 1;
            if i > 0 && i <= r {
                in_cost[i] += f64::from(q.abs());
            }
        } else {
            let j = flip_index(
                |j| (q - bias(j)).partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater),
                q,
                step,
                r,
                false,
            );
            out_drop[j] += 1;
            if j > 0 && j <= r {
                out_cost[j] += f64::from(q.abs());
            }
        }
    }
    // Cumulative: inter[i] = |X̂ ∩ M| at a = iδ; outside_fg[j] = |X̂ \ M| at c = jδ.
    let mut inter = vec![0u64; r + 1];
    let mut cost_in = vec![0f64; r + 1];
    let (mut acc, mut cacc) = (0u64, 0f64);
    for i in 0..=r {
        acc += in_gain[i];
        cacc += in_cost[i];
        inter[i] = acc;
        cost_in[i] = cacc;
    }
    let outside_total: u64 = out_drop.iter().sum();
    let mut outside_fg = vec![0u64; r + 1];
    let mut cost_out = vec![0f64; r + 1];
    let (mut dropped, mut cacc) = (0u64, 0f64);
    for j in 0..=r {
        dropped += out_drop[j];
        cacc += out_cost[j];
        outside_fg[j] = outside_total - dropped;
        cost_out[j] = cacc;
    }
    let pair_iou = |i: usize, j: usize| inter[i] as f64 / (area + outside_fg[j]) as f64;
    let mut choice = None;
    for round in 0..=r {
        // Least cost first; among equal costs the smaller total shift.
        let mut best: Option<(f64, usize, usize)> = None;
        // The shell max(i, j) = round.
        let shell = (0..=round)
            .map(|j| (round, j))
            .chain((0..round).map(|i| (i, round)));
        for (i, j) in shell {
            if pair_iou(i, j) >= params.iou {
                let cost = cost_in[i] + cost_out[j];
                if best.is_none_or(|(c, bi, bj)| cost < c || (cost == c && i + j < bi + bj)) {
                    best = Some((cost, i, j));
                }
            }
        }
        if let Some((_, i, j)) = best {
            choice = Some((i, j));
            break;
        }
    }
    let (i, j) = choice.unwrap_or((r, r));
    let target = shifted(logits, &mask01, bias(i), bias(j));
    let got = iou(&target, &mask01);
    LatentTarget {
        target,
        inside: bias(i),
        outside: bias(j),
        iou: got,
        satisfied: got >= params.iou,
    }
}

/// The smallest grid index in 0..=r at which `holds` becomes true (it is monotone in the
/// index), or r+1 if never. Starts from the analytic guess and corrects it, so float rounding
/// of `iδ` cannot make the bucket disagree with `holds`.
fn flip_index(holds: impl Fn(usize) -> bool, q: f32, step: f32, r: usize, inside: bool) -> usize {
    if !q.is_finite() {
        // NaN is never foreground and ±inf cannot be moved by a finite bias: decided at 0.
        return if holds(0) { 0 } else { r + 1 };
    }
    let guess = if inside {
        (-q / step).floor() + 1.0
    } else {
        (q / step).floor() + 1.0
    };
    let mut i = if guess <= 0.0 {
        0
    } else {
        (guess as usize).min(r + 1)
    };
    while i > 0 && holds(i - 1) {
        i -= 1;
    }
    while i <= r && !holds(i) {
        i += 1;
    }
    i
}

/// Latent targets for a batch: `logits` and `masks` are `n` consecutive elements of `m2`
/// pixels each; element e's search reads only its own slice. Returns the 0/1 targets as f32
/// and the fraction of elements whose IoU constraint was met.
pub fn latent_targets(
    logits: &[f32],
    masks: &[u8],
    m2: usize,
    params: &RslParams,
) -> Result<(Vec<f32>, f64), ModelError> {
    if m2 == 0 || logits.len() != masks.len() || !logits.len().is_multiple_of(m2) {
        return Err(ModelError::Input(format!(
            "latent_targets: {} logits, {} mask pixels, {m2} per element",
            logits.len(),
            masks.len()
        )));
    }
    let n = logits.len() / m2;
    let mut out = Vec::with_capacity(logits.len());
    let mut met = 0usize;
    for (q, m) in logits.chunks_exact(m2).zip(masks.chunks_exact(m2)) {
        let t = latent_target(q, m, params);
        met += usize::from(t.satisfied);
        out.extend(t.target.iter().map(|&v| f32::from(v)));
    }
    Ok((out, if n == 0 { 1.0 } else { met as f64 / n as f64 }))
}

/// Mean binary cross-entropy with logits: `targets` in [0,1], same shape as `logits`.
/// Uses log-sigmoid for stability: −[t·log σ(x) + (1−t)·log σ(−x)].
pub fn bce_with_logits<const D: usize>(logits: Tensor<D>, targets: Tensor<D>) -> Tensor<1> {
    let pos = log_sigmoid(logits.clone());
    let neg = log_sigmoid(logits.neg());
    let one_minus = targets.clone().neg().add_scalar(1.0);
    (targets * pos + one_minus * neg).neg().mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn brute_best_iou(logits: &[f32], mask: &[u8], p: &RslParams) -> f64 {
        let mut best = 0f64;
        for i in 0..=p.rounds {
            for j in 0..=p.rounds {
                let t = shifted(logits, mask, i as f32 * p.step, j as f32 * p.step);
                best = best.max(iou(&t, mask));
            }
        }
        best
    }

    #[test]
    fn b_one_gives_back_the_mask() {
        let mask = vec![0, 1, 1, 0, 1, 0, 0, 0, 1];
        let logits = vec![3.0, -2.0, 0.5, 1.0, -9.0, 0.0, 2.0, -1.0, 4.0];
        let p = RslParams {
            iou: 1.0,
            ..Default::default()
        };
        let t = latent_target(&logits, &mask, &p);
        assert_eq!(t.target, mask);
        assert!(t.satisfied);
    }

    #[test]
    fn confident_correct_prediction_is_kept() {
        let mask = vec![1, 1, 0, 0];
        let logits = vec![5.0, 5.0, -5.0, -5.0];
        let t = latent_target(&logits, &mask, &RslParams::default());
        assert_eq!(t.target, mask);
        assert_eq!((t.inside, t.outside), (0.0, 0.0));
    }

    #[test]
    fn prediction_already_within_b_is_not_changed() {
        // The prediction disagrees with the noisy mask on one pixel of eight: IoU 7/8 ≥ 0.75,
        // so the robust target is the prediction, not the noisy mask.
        let mask = vec![1, 1, 1, 1, 1, 1, 1, 1, 0, 0];
        let logits = vec![2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, -3.0, -2.0, -2.0];
        let t = latent_target(&logits, &mask, &RslParams::default());
        assert_eq!(t.target, vec![1, 1, 1, 1, 1, 1, 1, 0, 0, 0]);
        assert!((t.iou - 7.0 / 8.0).abs() < 1e-12);
    }

    #[test]
    fn the_cheaper_bias_is_chosen() {
        // Mask has 4 pixels; the prediction misses two of them barely (−0.05) and adds two
        // outside pixels (+0.15): IoU 2/6. Raising `a` by one step recovers both missed
        // pixels: IoU 4/6 < 0.75 — the outside bias must also move, but only as far as needed
        // (two steps), and `a` no further than one step.
        let mask = vec![1, 1, 1, 1, 0, 0, 0, 0];
        let logits = vec![1.0, 1.0, -0.05, -0.05, 0.15, 0.15, -1.0, -1.0];
        let p = RslParams::default();
        let t = latent_target(&logits, &mask, &p);
        assert!(t.satisfied, "{t:?}");
        assert_eq!(t.target, vec![1, 1, 1, 1, 0, 0, 0, 0]);
        assert!(
            (t.inside - 0.1).abs() < 1e-6 && (t.outside - 0.2).abs() < 1e-6,
            "{t:?}"
        );
    }

    #[test]
    fn unreachable_target_uses_the_full_budget() {
        let mask = vec![1, 1, 0, 0];
        let logits = vec![-100.0, -100.0, 100.0, 100.0];
        let p = RslParams::default();
        let t = latent_target(&logits, &mask, &p);
        assert!(!t.satisfied);
        assert_eq!(t.target, vec![0, 0, 1, 1]);
        assert!((t.inside - 2.5).abs() < 1e-5 && (t.outside - 2.5).abs() < 1e-5);
    }

    #[test]
    fn batch_rejects_mismatched_lengths() {
        assert!(latent_targets(&[0.0; 8], &[0; 7], 4, &RslParams::default()).is_err());
        assert!(latent_targets(&[0.0; 8], &[0; 8], 3, &RslParams::default()).is_err());
    }

    #[test]
    fn bce_matches_the_formula() {
        let device = burn::tensor::Device::flex();
        let x = Tensor::<1>::from_data(
            burn::tensor::TensorData::new(vec![2.0f32, -1.0], [2]),
            &device,
        );
        let t = Tensor::<1>::from_data(
            burn::tensor::TensorData::new(vec![1.0f32, 1.0], [2]),
            &device,
        );
        let got = bce_with_logits(x, t)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()[0];
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        let want = -(sig(2.0).ln() + sig(-1.0).ln()) / 2.0;
        assert!((got - want).abs() < 1e-5, "{got} {want}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        #[test]
        fn target_meets_b_whenever_reachable(
            pixels in prop::collection::vec((-4.0f32..4.0, any::<bool>()), 1..80),
            b in 0.3f64..0.99,
        ) {
            let logits: Vec<f32> = pixels.iter().map(|p| p.0).collect();
            let mask: Vec<u8> = pixels.iter().map(|p| u8::from(p.1)).collect();
            let p = RslParams { iou: b, ..Default::default() };
            let t = latent_target(&logits, &mask, &p);
            prop_assert!((t.iou - iou(&t.target, &mask)).abs() < 1e-12);
            let reachable = mask.iter().all(|&m| m == 0) || brute_best_iou(&logits, &mask, &p) >= b;
            prop_assert_eq!(t.satisfied, reachable);
            if reachable {
                prop_assert!(t.iou >= b);
            }
            // The target is exactly X̂(a, c) for the reported biases.
            if mask.iter().any(|&m| m != 0) {
                prop_assert_eq!(&t.target, &shifted(&logits, &mask, t.inside, t.outside));
            }
        }

        #[test]
        fn search_reads_only_its_own_element(
            pixels in prop::collection::vec((-4.0f32..4.0, any::<bool>()), 16),
            which in 0usize..3,
        ) {
            let logits: Vec<f32> = pixels.iter().map(|p| p.0).collect();
            let mask: Vec<u8> = pixels.iter().map(|p| u8::from(p.1)).collect();
            let p = RslParams::default();
            let alone = latent_targets(&logits, &mask, 16, &p).unwrap().0;
            // Three elements: ours at `which`, neighbours poisoned with NaN logits and full masks.
            let mut batch_q = vec![f32::NAN; 48];
            let mut batch_m = vec![1u8; 48];
            batch_q[which * 16..which * 16 + 16].copy_from_slice(&logits);
            batch_m[which * 16..which * 16 + 16].copy_from_slice(&mask);
            let (all, _) = latent_targets(&batch_q, &batch_m, 16, &p).unwrap();
            prop_assert_eq!(&all[which * 16..which * 16 + 16], &alone[..]);
        }

        #[test]
        fn least_shell_is_minimal(
            pixels in prop::collection::vec((-3.0f32..3.0, any::<bool>()), 2..40),
        ) {
            // No pair in an earlier shell (smaller max bias) meets the constraint.
            let logits: Vec<f32> = pixels.iter().map(|p| p.0).collect();
            let mask: Vec<u8> = pixels.iter().map(|p| u8::from(p.1)).collect();
            prop_assume!(mask.iter().any(|&m| m != 0));
            let p = RslParams::default();
            let t = latent_target(&logits, &mask, &p);
            prop_assume!(t.satisfied);
            let shell = ((t.inside.max(t.outside)) / p.step).round() as usize;
            if shell > 0 {
                let prev = shell - 1;
                for i in 0..=prev {
                    for j in 0..=prev {
                        let x = shifted(&logits, &mask, i as f32 * p.step, j as f32 * p.step);
                        prop_assert!(iou(&x, &mask) < p.iou);
                    }
                }
            }
        }
    }
}
