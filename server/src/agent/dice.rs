//! The equations of DICE-RL (docs/ALGORITHM.md, "One gradient step" and "Acting"), one function
//! each. Shapes: `E` heads, `B` states, `K` latents per state, `C = h*A` chunk width.
//! No replay indexing, I/O or transport types belong here.

use crate::config::{FilterVariant, HeadReductionKind, RlAverage, TargetLatents};
/// The target critics' Polyak update (one function with pretraining's EMA, in `nets`).
pub use crate::nets::store::polyak_update;
use tch::{Device, Kind, Tensor};

/// How the ensemble axis (dim 0) is collapsed; one helper for every use (target, actor,
/// filter, best-of-N) so a switch changes all of them together.
#[derive(Debug, Clone, Copy)]
pub struct HeadReduction {
    kind: HeadReductionKind,
    /// Heads of the random pair (drawn once per gradient step, REDQ/RLPD style).
    pair: (i64, i64),
}

impl HeadReduction {
    /// A reduction; `pair` is only used by `random_pair`.
    pub fn new(kind: HeadReductionKind, pair: (i64, i64)) -> Self {
        Self { kind, pair }
    }

    /// Minimum over all heads: the reference code's choice everywhere.
    pub fn min() -> Self {
        Self::new(HeadReductionKind::Min, (0, 1))
    }

    /// `q` `[E, ...]` -> `[...]`.
    pub fn reduce(&self, q: &Tensor) -> Tensor {
        match self.kind {
            HeadReductionKind::Min => q.amin(0, false),
            HeadReductionKind::Mean => q.mean_dim(0, false, Kind::Float),
            HeadReductionKind::RandomPair => q.get(self.pair.0).minimum(&q.get(self.pair.1)),
        }
    }
}

/// Executed chunk `a = pi_pre(s, z) + r_theta(s, z)`, all `[.., C]`.
pub fn residual_action(a_pre: &Tensor, residual: &Tensor) -> Tensor {
    a_pre + residual
}

/// n-step chunk TD target
/// `y = sum_{j<n} gamma^j R_{t+jh} + gamma^n (1 - done) * mean_k reduce_i Q'_i(s', a'_k)`
/// (`TargetLatents::Mean`, the reference), or `max_k` in place of `mean_k`
/// (`TargetLatents::Max`: the value of best-of-K at `s'`), or the target's value of the
/// latent the online critic ranks first, `reduce_i Q'_i(s', a'_{k*})` with
/// `k* = argmax_k reduce_i Q_i(s', a'_k)` (`TargetLatents::DoubleMax`: best-of-K chosen
/// by one critic and valued by the other, as double Q-learning does against the max's
/// overestimation; `chooser` is the online critic's reduced Q `[B, K_target]`). The first
/// term is `nstep_return` `[B]` and `gamma^n (1 - done)` is `discount` `[B]` (both
/// precomputed by the replay); `q_next` is `[E, B, K_target]`. Call under no_grad.
///
/// # Panics
/// With `TargetLatents::DoubleMax` and no `chooser` (a bug in the caller).
pub fn td_target(
    nstep_return: &Tensor,
    discount: &Tensor,
    q_next: &Tensor,
    chooser: Option<&Tensor>,
    red: HeadReduction,
    latents: TargetLatents,
) -> Tensor {
    let q = red.reduce(q_next);
    let q_bar = match latents {
        TargetLatents::Mean => q.mean_dim(-1, false, Kind::Float),
        TargetLatents::Max => q.amax(-1, false),
        TargetLatents::DoubleMax => {
            let chooser = chooser.expect("double_max needs the online critic's values");
            q.gather(-1, &chooser.argmax(-1, true), false)
                .squeeze_dim(-1)
        }
    };
    nstep_return + discount * q_bar
}

/// Critic loss: sum over heads of the MSE to `y`, on the buffer action. `q` `[E, B]`, `y` `[B]`.
pub fn critic_loss(q: &Tensor, y: &Tensor) -> Tensor {
    (q - y.unsqueeze(0))
        .square()
        .mean_dim(-1, false, Kind::Float)
        .sum(Kind::Float)
}

/// The support of a histogram critic (`critic.value = "hl_gauss"`): `bins` values spaced
/// evenly over `[v_min, v_max]`, the centres of bins of width `w = (v_max - v_min) / bins`.
#[derive(Debug)]
pub struct HlGauss {
    /// Bin centres `[bins]`.
    centers: Tensor,
    /// Bin edges `[bins + 1]`, from `v_min` to `v_max`.
    edges: Tensor,
    v_min: f64,
    v_max: f64,
    /// The Gaussian's standard deviation in value units (`sigma` bin widths).
    sigma: f64,
}

impl HlGauss {
    /// A support of `bins` bins over `[v_min, v_max]`, targets smeared by `sigma_bins` bin
    /// widths, on `device`.
    pub fn new(bins: usize, v_min: f64, v_max: f64, sigma_bins: f64, device: Device) -> Self {
        let w = (v_max - v_min) / bins as f64;
        let edges = Tensor::linspace(v_min, v_max, bins as i64 + 1, (Kind::Float, device));
        let centers = edges.narrow(0, 0, bins as i64) + w / 2.0;
        Self {
            centers,
            edges,
            v_min,
            v_max,
            sigma: sigma_bins * w,
        }
    }

    /// Number of bins.
    pub fn bins(&self) -> i64 {
        self.centers.size()[0]
    }

    /// The histogram's mean `Q = sum_i softmax(logits)_i c_i`: `[..., bins]` -> `[...]`.
    pub fn value(&self, logits: &Tensor) -> Tensor {
        (logits.softmax(-1, Kind::Float) * &self.centers).sum_dim_intlist(-1, false, Kind::Float)
    }

    /// HL-Gauss target distribution of each `y` `[B]` -> `[B, bins]`: the mass a Gaussian
    /// `N(y, sigma^2)` puts in each bin, renormalised to the support,
    /// `p_i = (Phi((e_{i+1} - y) / sigma) - Phi((e_i - y) / sigma)) / (Phi((e_K - y) / sigma)
    /// - Phi((e_0 - y) / sigma))`, with `y` first clipped to `[v_min, v_max]`.
    pub fn target_probs(&self, y: &Tensor) -> Tensor {
        let y = y.clamp(self.v_min, self.v_max).unsqueeze(-1);
        let z = (&self.edges - y) / (self.sigma * std::f64::consts::SQRT_2);
        let cdf = z.erf();
        let k = self.bins();
        let mass = cdf.narrow(-1, 1, k) - cdf.narrow(-1, 0, k);
        let total = cdf.narrow(-1, k, 1) - cdf.narrow(-1, 0, 1);
        mass / total
    }
}

/// Critic loss of a histogram critic: sum over heads of the mean over rows of the
/// cross-entropy `-sum_i p_i(y) log softmax(logits)_i` (`HlGauss::target_probs`), on the
/// buffer action. `logits` `[E, B, bins]`, `y` `[B]` (no gradient).
pub fn critic_loss_hl_gauss(logits: &Tensor, y: &Tensor, support: &HlGauss) -> Tensor {
    let p = support.target_probs(y).unsqueeze(0);
    let log_q = logits.log_softmax(-1, Kind::Float);
    -(p * log_q)
        .sum_dim_intlist(-1, false, Kind::Float)
        .mean_dim(-1, false, Kind::Float)
        .sum(Kind::Float)
}

/// RL term of the actor: `-sum_{b,k} m_b Q(s_b, a_cur_bk) / D`, scaled by `1 / mean|Q|`
/// over the selected rows (detached) when `q_normalize`. `D` is all `B*K` pairs for
/// `RlAverage::Batch` (reference: the term weighs the online share of the batch) or the
/// selected pairs for `RlAverage::OnlineRows`. `q_cur` `[B, K]` (reduced over heads),
/// `rl_mask` `m` `[B]`. Zero when no row is selected.
pub fn actor_rl_loss(
    q_cur: &Tensor,
    rl_mask: &Tensor,
    q_normalize: bool,
    average: RlAverage,
) -> Tensor {
    let w = rl_mask.unsqueeze(-1).expand_as(q_cur);
    let selected = w.sum(Kind::Float).clamp_min(1.0);
    let sum_q = (q_cur * &w).sum(Kind::Float);
    let mean_q = match average {
        RlAverage::Batch => sum_q / q_cur.numel().max(1) as f64,
        RlAverage::OnlineRows => sum_q / &selected,
    };
    if q_normalize {
        let scale = ((q_cur.abs() * &w).sum(Kind::Float) / &selected)
            .detach()
            .clamp_min(1e-6);
        -mean_q / scale
    } else {
        -mean_q
    }
}

/// Inputs of the BC filter.
pub struct FilterInputs<'a> {
    /// `reduce_i Q_i(s, a_cur_k)` `[B, K]`.
    pub q_cur: &'a Tensor,
    /// `reduce_i Q_i(s, a_pre_k)` `[B, K]`.
    pub q_pre: &'a Tensor,
    /// `reduce_i Q_i(s, a_buffer)` `[B]`.
    pub q_buffer: &'a Tensor,
    /// Monte-Carlo return `G_hat(s)` `[B]`.
    pub mc_return: &'a Tensor,
    /// 1 for demo rows `[B]`.
    pub is_demo: &'a Tensor,
}

/// BC filter `F_{b,k}` (1 = BC dropped):
/// `F = [Q(s, a_cur) > Q(s, a_pre)] and [Q(s, a_x) - G_hat(s) < eps]`, where `a_x` is the
/// buffer action (reference) or `a_cur` (paper, Eq. 5). All zeros while `!active`
/// (warm-up); zero on demo rows when `demo_keep_bc`. Returns `[B, K]` floats.
pub fn bc_filter(
    x: &FilterInputs<'_>,
    eps: f64,
    variant: FilterVariant,
    active: bool,
    demo_keep_bc: bool,
) -> Tensor {
    if !active {
        return x.q_cur.zeros_like();
    }
    let improves = x.q_cur.gt_tensor(x.q_pre);
    let consistent = match variant {
        FilterVariant::BufferAction => (x.q_buffer - x.mc_return)
            .lt(eps)
            .unsqueeze(-1)
            .expand_as(x.q_cur),
        FilterVariant::CurrentAction => (x.q_cur - x.mc_return.unsqueeze(-1)).le(eps),
    };
    let mut f = improves.logical_and(&consistent).to_kind(Kind::Float);
    if demo_keep_bc {
        f *= (-x.is_demo + 1.0).unsqueeze(-1);
    }
    f
}

/// Filtered BC term `beta * mean_{b,k}[(1 - F_bk) * mean_C (a_cur_bk - a_pre_bk)^2]`.
/// `a_cur`, `a_pre` `[B, K, C]`, `filter` `[B, K]`.
pub fn bc_loss(a_cur: &Tensor, a_pre: &Tensor, filter: &Tensor, beta: f64) -> Tensor {
    let per_sample = (a_cur - a_pre).square().mean_dim(-1, false, Kind::Float);
    ((-filter + 1.0) * per_sample).mean(Kind::Float) * beta
}

/// Best-of-N: index of the highest-valued candidate per state. `q` `[S, K]` -> `[S]`.
pub fn best_of_n(q: &Tensor) -> Tensor {
    q.argmax(-1, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v)
    }

    fn vals(x: &Tensor) -> Vec<f32> {
        Vec::try_from(x.flatten(0, -1)).unwrap()
    }

    #[test]
    fn td_target_takes_min_over_heads_then_mean_over_latents() {
        // Two heads, one state, two next latents: min -> [1, 2], mean -> 1.5.
        let q_next = t(&[1.0, 4.0, 3.0, 2.0]).view([2, 1, 2]);
        let y = td_target(
            &t(&[0.5]),
            &t(&[0.9]),
            &q_next,
            None,
            HeadReduction::min(),
            TargetLatents::Mean,
        );
        assert!((vals(&y)[0] - (0.5 + 0.9 * 1.5)).abs() < 1e-6);
        // Max over the latents: best-of-2 at s' is worth 2.
        let y = td_target(
            &t(&[0.5]),
            &t(&[0.9]),
            &q_next,
            None,
            HeadReduction::min(),
            TargetLatents::Max,
        );
        assert!((vals(&y)[0] - (0.5 + 0.9 * 2.0)).abs() < 1e-6);
        // Double max: the online critic prefers latent 0, so the target's value of latent
        // 0 (1), not the target's own best (2).
        let chooser = t(&[5.0, 3.0]).view([1, 2]);
        let y = td_target(
            &t(&[0.5]),
            &t(&[0.9]),
            &q_next,
            Some(&chooser),
            HeadReduction::min(),
            TargetLatents::DoubleMax,
        );
        assert!((vals(&y)[0] - (0.5 + 0.9 * 1.0)).abs() < 1e-6);
    }

    #[test]
    fn td_target_respects_done_through_discount() {
        let q_next = Tensor::ones([3, 2, 4], (Kind::Float, Device::Cpu)) * 7.0;
        let y = td_target(
            &t(&[1.0, 1.0]),
            &t(&[0.0, 0.5]),
            &q_next,
            None,
            HeadReduction::min(),
            TargetLatents::Mean,
        );
        assert_eq!(vals(&y), vec![1.0, 4.5]);
    }

    #[test]
    fn head_reductions_min_mean_and_pair() {
        let q = t(&[1.0, 5.0, 3.0, 2.0, 4.0, 0.0]).view([3, 2]);
        assert_eq!(vals(&HeadReduction::min().reduce(&q)), vec![1.0, 0.0]);
        assert_eq!(
            vals(&HeadReduction::new(HeadReductionKind::Mean, (0, 1)).reduce(&q)),
            vec![8.0 / 3.0, 7.0 / 3.0]
        );
        assert_eq!(
            vals(&HeadReduction::new(HeadReductionKind::RandomPair, (1, 2)).reduce(&q)),
            vec![3.0, 0.0]
        );
    }

    #[test]
    fn critic_loss_sums_heads_of_mse() {
        let q = t(&[1.0, 2.0, 0.0, 0.0]).view([2, 2]);
        let loss = critic_loss(&q, &t(&[1.0, 0.0]));
        // head 0: (0 + 4)/2 = 2; head 1: (1 + 0)/2 = 0.5.
        assert!((f64::try_from(loss).unwrap() - 2.5).abs() < 1e-6);
    }

    #[test]
    fn actor_rl_loss_masks_rows_and_averages_over_the_batch() {
        // Row 0 (online) has Q 2 and 4, row 1 (demo) is masked out.
        let q = t(&[2.0, 4.0, 100.0, 100.0]).view([2, 2]);
        let mask = t(&[1.0, 0.0]);
        let loss = |norm, avg| f64::try_from(actor_rl_loss(&q, &mask, norm, avg)).unwrap();
        // Batch: (2 + 4) / 4 pairs; the |Q| scale is the online rows' mean, 3.
        assert!((loss(false, RlAverage::Batch) + 1.5).abs() < 1e-6);
        assert!((loss(true, RlAverage::Batch) + 0.5).abs() < 1e-6);
        // Online rows: (2 + 4) / 2, 1 / (1 - r) = 2 times stronger at r = 0.5.
        assert!((loss(false, RlAverage::OnlineRows) + 3.0).abs() < 1e-6);
        assert!((loss(true, RlAverage::OnlineRows) + 1.0).abs() < 1e-6);
        for avg in [RlAverage::Batch, RlAverage::OnlineRows] {
            let none = actor_rl_loss(&q, &t(&[0.0, 0.0]), true, avg);
            assert_eq!(f64::try_from(none).unwrap(), 0.0);
        }
    }

    /// The filter on one latent per row; each row is `[q_cur, q_pre, q_buffer, G_hat, is_demo]`.
    fn filter(
        rows: &[[f32; 5]],
        variant: FilterVariant,
        active: bool,
        demo_keep_bc: bool,
    ) -> Vec<f32> {
        let col = |j: usize| t(&rows.iter().map(|r| r[j]).collect::<Vec<_>>());
        let (q_cur, q_pre) = (col(0).view([-1, 1]), col(1).view([-1, 1]));
        let (q_buffer, mc_return, is_demo) = (col(2), col(3), col(4));
        let x = FilterInputs {
            q_cur: &q_cur,
            q_pre: &q_pre,
            q_buffer: &q_buffer,
            mc_return: &mc_return,
            is_demo: &is_demo,
        };
        vals(&bc_filter(&x, -0.5, variant, active, demo_keep_bc))
    }

    #[test]
    fn bc_filter_truth_table() {
        // (improves, consistent) = (T,T), (T,F), (F,T), (F,F) with eps = -0.5.
        let rows = [
            [1.0, 0.0, 0.0, 1.0, 0.0],
            [1.0, 0.0, 1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0, 1.0, 0.0],
            [0.0, 1.0, 1.0, 1.0, 0.0],
        ];
        assert_eq!(
            filter(&rows, FilterVariant::BufferAction, true, true),
            vec![1.0, 0.0, 0.0, 0.0]
        );
        assert_eq!(
            filter(&rows, FilterVariant::BufferAction, false, true),
            vec![0.0; 4]
        );
    }

    #[test]
    fn bc_filter_keeps_bc_on_demo_rows() {
        let rows = [[1.0, 0.0, 0.0, 1.0, 1.0], [1.0, 0.0, 0.0, 1.0, 0.0]];
        assert_eq!(
            filter(&rows, FilterVariant::BufferAction, true, true),
            vec![0.0, 1.0]
        );
        assert_eq!(
            filter(&rows, FilterVariant::BufferAction, true, false),
            vec![1.0, 1.0]
        );
    }

    #[test]
    fn bc_filter_current_action_variant_scores_a_cur() {
        // q_cur - G = 1.0 - 2.0 = -1.0 <= -0.5 passes; q_buffer - G = 8 does not.
        let rows = [[1.0, 0.0, 10.0, 2.0, 0.0]];
        assert_eq!(
            filter(&rows, FilterVariant::CurrentAction, true, true),
            vec![1.0]
        );
        assert_eq!(
            filter(&rows, FilterVariant::BufferAction, true, true),
            vec![0.0]
        );
    }

    #[test]
    fn bc_loss_drops_filtered_samples() {
        let a_pre = Tensor::zeros([1, 2, 2], (Kind::Float, Device::Cpu));
        let a_cur = t(&[1.0, 1.0, 2.0, 2.0]).view([1, 2, 2]);
        let keep_all = bc_loss(&a_cur, &a_pre, &t(&[0.0, 0.0]).view([1, 2]), 10.0);
        assert!((f64::try_from(keep_all).unwrap() - 25.0).abs() < 1e-5);
        let drop_second = bc_loss(&a_cur, &a_pre, &t(&[0.0, 1.0]).view([1, 2]), 10.0);
        assert!((f64::try_from(drop_second).unwrap() - 5.0).abs() < 1e-5);
    }

    #[test]
    fn best_of_n_picks_the_argmax() {
        let q = t(&[0.1, 0.9, 0.3, 2.0, 1.0, 3.0]).view([2, 3]);
        let idx: Vec<i64> = Vec::try_from(best_of_n(&q)).unwrap();
        assert_eq!(idx, vec![1, 2]);
    }

    #[test]
    fn hl_gauss_target_is_a_distribution_whose_mean_is_the_target() {
        let support = HlGauss::new(51, 0.0, 1.0, 0.75, Device::Cpu);
        let y = t(&[0.0, 0.1, 0.5, 0.93, 1.0, -3.0, 7.0]);
        let p = support.target_probs(&y);
        assert_eq!(p.size(), vec![7, 51]);
        assert!(f64::try_from(p.min()).unwrap() >= 0.0);
        for (i, total) in vals(&p.sum_dim_intlist(-1, false, Kind::Float))
            .iter()
            .enumerate()
        {
            assert!((total - 1.0).abs() < 1e-5, "row {i} sums to {total}");
        }
        // Away from the edges the histogram's mean is the target itself; at an edge the
        // truncated Gaussian's mean sits inside the support; outside, y is clipped first.
        let mean = vals(&support.value(&p.log()));
        for (m, want) in mean.iter().zip([0.0, 0.1, 0.5, 0.93]).skip(1) {
            assert!((m - want).abs() < 1e-3, "mean {m}, target {want}");
        }
        assert!(mean[0] > 0.0 && mean[0] < 0.02, "at v_min: {}", mean[0]);
        assert!((mean[5] - mean[0]).abs() < 1e-6 && (mean[6] - mean[4]).abs() < 1e-6);
    }

    #[test]
    fn hl_gauss_loss_is_smallest_at_the_target_distribution() {
        let support = HlGauss::new(21, -1.0, 2.0, 0.75, Device::Cpu);
        let y = t(&[0.3, 1.7]);
        // Far bins get exactly 0 mass: floor them so the logits stay finite.
        let logits_of = |y: &Tensor| support.target_probs(y).clamp_min(1e-12).log().unsqueeze(0);
        let at_target = logits_of(&y);
        let best = f64::try_from(critic_loss_hl_gauss(&at_target, &y, &support)).unwrap();
        let shifted = logits_of(&(&y + 0.2));
        let worse = f64::try_from(critic_loss_hl_gauss(&shifted, &y, &support)).unwrap();
        assert!(best < worse, "{best} vs {worse}");
        // Two identical heads: the loss sums over heads.
        let two = Tensor::cat(&[&at_target, &at_target], 0);
        let sum = f64::try_from(critic_loss_hl_gauss(&two, &y, &support)).unwrap();
        assert!((sum - 2.0 * best).abs() < 1e-6);
        // The gradient of the loss in the logits is softmax - p: zero at the target.
        let logits = at_target.detach().set_requires_grad(true);
        critic_loss_hl_gauss(&logits, &y, &support).backward();
        let g = f64::try_from(logits.grad().abs().max()).unwrap();
        assert!(g < 1e-5, "gradient at the optimum {g}");
    }
}
