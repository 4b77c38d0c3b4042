use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::cfg;
use crate::replay::{
    build_chunk_transitions, chunk_rewards, discounts, mc_returns, next_obs_indices, nstep_returns,
    Episode, ReplayConfig, ReplayError,
};

/// Episode with one-wide obs `s_i = i`, actions `a_i = 10 + i` and the given rewards.
fn counting_episode(rewards: &[f32], terminated: bool) -> Episode {
    let t_len = rewards.len();
    Episode::new(
        (0..=t_len).map(|i| i as f32).collect(),
        (0..t_len).map(|i| 10.0 + i as f32).collect(),
        rewards.to_vec(),
        terminated,
    )
}

fn assert_close(actual: &[f32], expected: &[f32]) {
    assert_eq!(actual.len(), expected.len(), "{actual:?} vs {expected:?}");
    for (a, e) in actual.iter().zip(expected) {
        assert!(
            (a - e).abs() <= 1e-5 * (1.0 + e.abs()),
            "{actual:?} vs {expected:?}"
        );
    }
}

#[test]
fn chunk_rewards_sum_h_steps_and_only_existing_rewards_at_the_end() {
    let r = [1.0, 2.0, 3.0, 4.0, 5.0];
    assert_close(&chunk_rewards(&r, 2), &[3.0, 5.0, 7.0, 9.0, 5.0]);
    assert_close(&chunk_rewards(&r, 3), &[6.0, 9.0, 12.0, 9.0, 5.0]);
    assert_close(&chunk_rewards(&r, 1), &r);
}

#[test]
fn chunk_actions_past_the_end_repeat_the_last_action() {
    let ep = counting_episode(&[0.0; 5], true);
    let tr = build_chunk_transitions(&cfg(3, 1, 0.9), &ep).expect("valid episode");
    assert_eq!(&tr.actions[..3], &[10.0, 11.0, 12.0]);
    assert_eq!(&tr.actions[9..12], &[13.0, 14.0, 14.0]);
    assert_eq!(&tr.actions[12..15], &[14.0, 14.0, 14.0]);
    assert_eq!(tr.len, 5);
    assert_eq!(tr.obs, vec![0.0, 1.0, 2.0, 3.0, 4.0]);
}

#[test]
fn nstep_targets_stop_at_early_termination() {
    // T=5, h=2, n=3, gamma=0.5: R = [3, 5, 7, 9, 5], n_eff = [3, 2, 2, 1, 1].
    let ep = counting_episode(&[1.0, 2.0, 3.0, 4.0, 5.0], true);
    let tr = build_chunk_transitions(&cfg(2, 3, 0.5), &ep).expect("valid episode");
    // t=0: 3 + 0.5*7 + 0.25*5; t=1: 5 + 0.5*9; t=2: 7 + 0.5*5; t=3: 9; t=4: 5.
    assert_close(&tr.nstep_return, &[7.75, 9.5, 9.5, 9.0, 5.0]);
    // Every bootstrap index reaches T=5, the final (terminal) observation.
    assert_eq!(tr.next_obs, vec![5.0; 5]);
    assert_eq!(tr.discount, vec![0.0; 5]);
}

#[test]
fn nstep_targets_bootstrap_mid_episode_with_gamma_to_the_n() {
    // T=8, h=2, n=2, gamma=0.5, unit rewards: R = [2,2,2,2,2,2,2,1].
    let ep = counting_episode(&[1.0; 8], true);
    let tr = build_chunk_transitions(&cfg(2, 2, 0.5), &ep).expect("valid episode");
    assert_close(&tr.chunk_reward, &[2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 1.0]);
    assert_close(&tr.nstep_return, &[3.0, 3.0, 3.0, 3.0, 3.0, 2.5, 2.0, 1.0]);
    assert_eq!(tr.next_obs, vec![4.0, 5.0, 6.0, 7.0, 8.0, 8.0, 8.0, 8.0]);
    assert_close(&tr.discount, &[0.25, 0.25, 0.25, 0.25, 0.0, 0.0, 0.0, 0.0]);
}

#[test]
fn mc_returns_discount_non_overlapping_chunks_to_the_end() {
    let ep = counting_episode(&[1.0, 2.0, 3.0, 4.0, 5.0], false);
    let tr = build_chunk_transitions(&cfg(2, 1, 0.5), &ep).expect("valid episode");
    // G_0 = 3 + 0.5*7 + 0.25*5, G_1 = 5 + 0.5*9, G_2 = 7 + 0.5*5, G_3 = 9, G_4 = 5.
    assert_close(&tr.mc_return, &[7.75, 9.5, 9.5, 9.0, 5.0]);
}

#[test]
fn timeout_as_terminal_stops_bootstrap_on_truncation() {
    let ep = counting_episode(&[1.0, 2.0, 3.0, 4.0, 5.0], false);
    let c = ReplayConfig {
        timeout_as_terminal: true,
        ..cfg(2, 3, 0.5)
    };
    let tr = build_chunk_transitions(&c, &ep).expect("valid episode");
    assert_eq!(tr.discount, vec![0.0; 5]);
}

#[test]
fn truncation_bootstraps_when_timeout_is_not_terminal() {
    let ep = counting_episode(&[1.0, 2.0, 3.0, 4.0, 5.0], false);
    let c = ReplayConfig {
        timeout_as_terminal: false,
        ..cfg(2, 3, 0.5)
    };
    let tr = build_chunk_transitions(&c, &ep).expect("valid episode");
    // gamma^{n_eff} with n_eff = [3, 2, 2, 1, 1].
    assert_close(&tr.discount, &[0.125, 0.25, 0.25, 0.5, 0.5]);
    assert_eq!(tr.next_obs, vec![5.0; 5]);
}

#[test]
fn termination_is_done_even_when_timeout_is_not_terminal() {
    let ep = counting_episode(&[1.0, 2.0, 3.0, 4.0, 5.0], true);
    let c = ReplayConfig {
        timeout_as_terminal: false,
        ..cfg(2, 3, 0.5)
    };
    let tr = build_chunk_transitions(&c, &ep).expect("valid episode");
    assert_eq!(tr.discount, vec![0.0; 5]);
}

/// Plain-loop reference for every per-step quantity: (R, nstep, next index, discount, MC).
#[allow(clippy::type_complexity)]
fn naive(
    r: &[f32],
    h: usize,
    n: usize,
    gamma: f32,
    done_at_end: bool,
) -> (Vec<f32>, Vec<f32>, Vec<usize>, Vec<f32>, Vec<f32>) {
    let t_len = r.len();
    let chunk: Vec<f32> = (0..t_len)
        .map(|t| (0..h).filter(|k| t + k < t_len).map(|k| r[t + k]).sum())
        .collect();
    let (mut nstep, mut next, mut disc, mut mc) = (vec![], vec![], vec![], vec![]);
    for t in 0..t_len {
        let (mut y, mut j) = (0.0f32, 0);
        while j < n && t + j * h < t_len {
            y += gamma.powi(j as i32) * chunk[t + j * h];
            j += 1;
        }
        nstep.push(y);
        let idx = if t + j * h < t_len { t + j * h } else { t_len };
        next.push(idx);
        let done = idx == t_len && done_at_end;
        disc.push(if done { 0.0 } else { gamma.powi(j as i32) });
        let (mut g, mut j) = (0.0f32, 0);
        while t + j * h < t_len {
            g += gamma.powi(j as i32) * chunk[t + j * h];
            j += 1;
        }
        mc.push(g);
    }
    (chunk, nstep, next, disc, mc)
}

#[test]
fn fast_return_helpers_match_naive_loops_on_random_episodes() {
    let mut rng = StdRng::seed_from_u64(7);
    for _ in 0..300 {
        let t_len = rng.random_range(1..40);
        let (h, n) = (rng.random_range(1..6), rng.random_range(1..5));
        let gamma: f32 = rng.random_range(0.0..1.0);
        let (term, timeout) = (rng.random_bool(0.5), rng.random_bool(0.5));
        let r: Vec<f32> = (0..t_len).map(|_| rng.random_range(-1.0..1.0)).collect();
        let (chunk, nstep, next, disc, mc) = naive(&r, h, n, gamma, term || timeout);
        let fast_chunk = chunk_rewards(&r, h);
        assert_close(&fast_chunk, &chunk);
        assert_close(&nstep_returns(&fast_chunk, h, n, gamma), &nstep);
        assert_eq!(next_obs_indices(t_len, h, n), next);
        assert_close(&discounts(t_len, h, n, gamma, term, timeout), &disc);
        assert_close(&mc_returns(&fast_chunk, h, gamma), &mc);

        // The assembled transitions agree too, including padded actions and next_obs rows.
        let mut ep = counting_episode(&r, term);
        ep.actions = (0..t_len).map(|_| rng.random_range(-1.0..1.0)).collect();
        let c = ReplayConfig {
            timeout_as_terminal: timeout,
            ..cfg(h, n, gamma)
        };
        let tr = build_chunk_transitions(&c, &ep).expect("valid episode");
        let padded: Vec<f32> = (0..t_len)
            .flat_map(|t| (0..h).map(move |k| (t + k).min(t_len - 1)))
            .map(|s| ep.actions[s])
            .collect();
        assert_eq!(tr.actions, padded);
        let next_f: Vec<f32> = next.iter().map(|&i| i as f32).collect();
        assert_eq!(tr.next_obs, next_f);
        assert_close(&tr.discount, &disc);
        assert_close(&tr.mc_return, &mc);
    }
}

#[test]
fn build_rejects_wrong_lengths_naming_the_field() {
    let mut ep = counting_episode(&[1.0, 2.0, 3.0], true);
    ep.obs.pop();
    let err = build_chunk_transitions(&cfg(2, 1, 0.9), &ep).expect_err("short obs");
    assert!(matches!(
        err,
        ReplayError::Length {
            field: "episode.obs",
            expected: 4,
            actual: 3
        }
    ));
    assert!(err.to_string().contains("episode.obs"));
    let mut ep = counting_episode(&[1.0, 2.0, 3.0], true);
    ep.actions.push(0.0);
    let err = build_chunk_transitions(&cfg(2, 1, 0.9), &ep).expect_err("long actions");
    assert!(matches!(
        err,
        ReplayError::Length {
            field: "episode.actions",
            expected: 3,
            actual: 4
        }
    ));
}

#[test]
fn build_rejects_empty_and_non_finite_episodes() {
    let empty = Episode::new(vec![0.0], vec![], vec![], true);
    let err = build_chunk_transitions(&cfg(2, 1, 0.9), &empty).expect_err("empty");
    assert!(matches!(err, ReplayError::EmptyEpisode));
    let nan = counting_episode(&[1.0, f32::NAN], true);
    let err = build_chunk_transitions(&cfg(2, 1, 0.9), &nan).expect_err("nan reward");
    assert!(matches!(
        err,
        ReplayError::NonFinite {
            field: "episode.rewards",
            index: 1,
            ..
        }
    ));
}

#[test]
fn build_carries_proposals_for_state_and_bootstrap_state() {
    let c = ReplayConfig {
        proposals: 1,
        ..cfg(2, 1, 0.9)
    };
    let mut ep = counting_episode(&[0.0; 3], false);
    // Proposal row i (width M*h*A = 2) is [100 + i, 200 + i].
    ep.proposals = Some(
        (0..=3)
            .flat_map(|i| [100.0 + i as f32, 200.0 + i as f32])
            .collect(),
    );
    let tr = build_chunk_transitions(&c, &ep).expect("valid episode");
    let props = tr.proposals.expect("configured");
    assert_eq!(props, vec![100.0, 200.0, 101.0, 201.0, 102.0, 202.0]);
    // next indices with h=2, n=1, T=3: [2, 3, 3].
    let next = tr.next_proposals.expect("configured");
    assert_eq!(next, vec![102.0, 202.0, 103.0, 203.0, 103.0, 203.0]);
}

#[test]
fn build_leaves_proposals_to_the_caller_when_the_episode_has_none() {
    let c = ReplayConfig {
        proposals: 2,
        ..cfg(2, 1, 0.9)
    };
    let tr = build_chunk_transitions(&c, &counting_episode(&[0.0; 3], true)).expect("valid");
    assert_eq!((tr.proposals, tr.next_proposals), (None, None));
    // Some proposals of the wrong length, or with none configured, are rejected.
    let mut ep = counting_episode(&[0.0; 3], true);
    ep.proposals = Some(vec![0.0; 4 * 4 - 1]);
    let err = build_chunk_transitions(&c, &ep).expect_err("short proposals");
    assert!(matches!(
        err,
        ReplayError::Length {
            field: "episode.proposals",
            expected: 16,
            actual: 15
        }
    ));
    ep.proposals = Some(vec![0.0; 4 * 2]);
    let err = build_chunk_transitions(&cfg(2, 1, 0.9), &ep).expect_err("unexpected");
    assert!(matches!(err, ReplayError::UnexpectedProposals { .. }));
}

#[test]
fn config_validation_rejects_zero_horizon_and_bad_gamma() {
    let ep = counting_episode(&[0.0; 3], true);
    let err = build_chunk_transitions(&cfg(0, 1, 0.9), &ep).expect_err("h = 0");
    assert!(matches!(
        err,
        ReplayError::InvalidConfig {
            field: "horizon",
            ..
        }
    ));
    let err = build_chunk_transitions(&cfg(2, 1, 1.5), &ep).expect_err("gamma > 1");
    assert!(matches!(
        err,
        ReplayError::InvalidConfig { field: "gamma", .. }
    ));
}

#[test]
fn demos_end_at_their_first_reward() {
    let mut ep = counting_episode(&[0.0, 0.0, 1.0, 0.0, 1.0], false);
    let m = 2;
    ep.proposals = Some((0..6 * m).map(|i| i as f32).collect());
    // Two cameras of 3-byte images, one per observation row.
    ep.images = vec![(0..18).collect(), (100..118).collect()];
    let cut = ep.ended_at_first_reward();
    assert_eq!(
        cut.images,
        vec![(0..12).collect::<Vec<u8>>(), (100..112).collect()]
    );
    assert_eq!(cut.rewards, vec![0.0, 0.0, 1.0]);
    assert!(cut.terminated);
    assert_eq!(cut.obs, vec![0.0, 1.0, 2.0, 3.0]);
    assert_eq!(cut.actions, vec![10.0, 11.0, 12.0]);
    assert_eq!(
        cut.proposals.unwrap(),
        (0..4 * m).map(|i| i as f32).collect::<Vec<_>>()
    );
    let never = counting_episode(&[0.0, 0.0], false);
    assert_eq!(never.ended_at_first_reward(), never);
    let last = counting_episode(&[0.0, 1.0], false).ended_at_first_reward();
    assert!(last.terminated && last.len() == 2);
}
