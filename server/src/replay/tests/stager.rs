use super::cfg;
use crate::replay::{
    build_chunk_transitions, EpisodeStager, ReplayBuffer, ReplayConfig, ReplayError, Step,
};

fn two_dim() -> ReplayConfig {
    ReplayConfig::new(2, 1, 2, 100)
}

#[test]
fn stager_interleaves_envs_and_returns_each_finished_episode() {
    let mut st = EpisodeStager::new(&two_dim()).expect("valid config");
    let push = |st: &mut EpisodeStager, env: u64, i: f32, end: bool| {
        let (o, n) = ([env as f32, i], [env as f32, i + 1.0]);
        st.push_step(env, &o, &[i], i, end, false, &n)
    };
    assert!(push(&mut st, 7, 0.0, false).expect("valid").is_none());
    assert!(push(&mut st, 9, 0.0, false).expect("valid").is_none());
    assert!(push(&mut st, 7, 1.0, false).expect("valid").is_none());
    assert_eq!((st.staged_steps(), st.open_episodes()), (3, 2));
    let ep = push(&mut st, 9, 1.0, true)
        .expect("valid")
        .expect("env 9 ended");
    assert_eq!(ep.obs, vec![9.0, 0.0, 9.0, 1.0, 9.0, 2.0]);
    assert_eq!(ep.actions, vec![0.0, 1.0]);
    assert_eq!(ep.rewards, vec![0.0, 1.0]);
    assert!(ep.terminated);
    assert_eq!((st.staged_steps(), st.open_episodes()), (2, 1));
    assert_eq!(st.episode_len(7), 2);
    let ep = push(&mut st, 7, 2.0, true)
        .expect("valid")
        .expect("env 7 ended");
    assert_eq!(ep.obs, vec![7.0, 0.0, 7.0, 1.0, 7.0, 2.0, 7.0, 3.0]);
    assert_eq!((st.staged_steps(), st.open_episodes()), (0, 0));
}

#[test]
fn stager_marks_truncated_episodes_as_not_terminated() {
    let mut st = EpisodeStager::new(&two_dim()).expect("valid config");
    let ep = st
        .push_step(1, &[0.0, 0.0], &[0.5], 1.0, false, true, &[1.0, 1.0])
        .expect("valid")
        .expect("truncation ends the episode");
    assert!(!ep.terminated);
    assert_eq!(ep.len(), 1);
}

#[test]
fn stager_leaves_state_unchanged_on_a_malformed_step() {
    let mut st = EpisodeStager::new(&two_dim()).expect("valid config");
    st.push_step(1, &[0.0, 0.0], &[0.5], 1.0, false, false, &[1.0, 1.0])
        .expect("valid");
    let err = st
        .push_step(1, &[0.0, 0.0], &[0.5, 0.5], 1.0, true, false, &[1.0, 1.0])
        .expect_err("two-wide action");
    assert!(matches!(
        err,
        ReplayError::Length {
            field: "step.action",
            expected: 1,
            actual: 2
        }
    ));
    assert!(err
        .to_string()
        .contains("step.action: expected length 1, got 2"));
    let err = st
        .push_step(2, &[0.0, 0.0], &[0.5], f32::NAN, false, false, &[1.0, 1.0])
        .expect_err("nan reward");
    assert!(matches!(
        err,
        ReplayError::NonFinite {
            field: "step.reward",
            ..
        }
    ));
    let err = st
        .push_step(1, &[0.0, 0.0], &[0.5], 1.0, true, false, &[1.0])
        .expect_err("short next_obs");
    assert!(matches!(
        err,
        ReplayError::Length {
            field: "step.next_obs",
            ..
        }
    ));
    assert_eq!(
        (st.staged_steps(), st.open_episodes(), st.episode_len(1)),
        (1, 1, 1)
    );
}

#[test]
fn stager_discard_drops_only_that_env() {
    let mut st = EpisodeStager::new(&two_dim()).expect("valid config");
    for env in [1, 2] {
        st.push_step(env, &[0.0, 0.0], &[0.5], 1.0, false, false, &[1.0, 1.0])
            .expect("valid");
    }
    assert_eq!(st.discard(1), 1);
    assert_eq!(st.discard(1), 0);
    assert_eq!(
        (st.staged_steps(), st.open_episodes(), st.episode_len(2)),
        (1, 1, 1)
    );
}

#[test]
fn stager_collects_proposals_including_the_final_state() {
    let c = ReplayConfig {
        proposals: 1,
        ..cfg(1, 1, 0.9)
    };
    let mut st = EpisodeStager::new(&c).expect("valid config");
    let step = |p: f32, end: bool, next: Option<&'static [f32]>| Step {
        obs: &[0.0],
        action: &[0.0],
        reward: 0.0,
        terminated: end,
        truncated: false,
        next_obs: &[1.0],
        proposals: Some(if p == 0.0 { &[10.0] } else { &[11.0] }),
        next_proposals: next,
    };
    let err = st
        .push(3, &step(0.0, false, None))
        .and(st.push(3, &step(1.0, true, None)));
    assert!(matches!(
        err,
        Err(ReplayError::MissingProposals {
            field: "step.next_proposals",
            ..
        })
    ));
    assert_eq!(st.episode_len(3), 1);
    let err = st.push_step(4, &[0.0], &[0.0], 0.0, false, false, &[0.0]);
    assert!(matches!(
        err,
        Err(ReplayError::MissingProposals {
            field: "step.proposals",
            ..
        })
    ));
    let ep = st
        .push(3, &step(1.0, true, Some(&[12.0])))
        .expect("valid")
        .expect("ended");
    assert_eq!(ep.proposals, Some(vec![10.0, 11.0, 12.0]));
}

#[test]
fn staged_episode_builds_and_inserts_one_row_per_step() {
    let c = two_dim();
    let mut st = EpisodeStager::new(&c).expect("valid config");
    let mut buf = ReplayBuffer::new(c.clone()).expect("valid config");
    for i in 0..5 {
        let (o, n) = ([0.0, i as f32], [0.0, i as f32 + 1.0]);
        if let Some(ep) = st
            .push_step(0, &o, &[0.0], 1.0, i == 4, false, &n)
            .expect("valid")
        {
            let tr = build_chunk_transitions(&c, &ep).expect("valid episode");
            buf.insert(&tr).expect("valid rows");
        }
    }
    assert_eq!(buf.len(), 5);
    assert_eq!(buf.total_inserted(), 5);
}
