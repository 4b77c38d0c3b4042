//! Behaviour tests of the slot-insertion task.

use super::*;

fn env() -> SlotInsert {
    SlotInsert::new(SlotInsertConfig::default()).expect("default config is valid")
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() < 1e-5
}

#[test]
fn same_seed_gives_same_episode() {
    let run = |seed: u64| {
        let mut e = env();
        let mut rng = SplitMix64::new(99);
        let mut traj = e.reset(seed);
        for _ in 0..e.max_steps() {
            let a = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
            let out = e.step(&a);
            traj.extend(out.obs);
            traj.push(out.reward);
        }
        traj
    };
    assert_eq!(run(5), run(5));
    assert_ne!(run(5), run(6));
}

#[test]
fn reset_samples_within_configured_ranges() {
    let mut e = env();
    for seed in 0..200 {
        let o = e.reset(seed);
        assert!(
            (-0.8..0.8).contains(&o[0]) && (0.6..0.9).contains(&o[1]),
            "{o:?}"
        );
        assert!((-0.4..0.4).contains(&o[2]) && o[3] == 0.0, "{o:?}");
        assert!(close(o[4], o[0] - o[2]) && close(o[5], o[1] + 0.6), "{o:?}");
    }
}

#[test]
fn bar_blocks_downward_move_and_tool_slides_along_it() {
    let mut e = env();
    e.reset_to(0.0, 0.35, 0.0).expect("free start");
    e.step(&[0.0, -1.0]);
    assert!(close(e.position().1, 0.25));
    for _ in 0..3 {
        e.step(&[0.0, -1.0]);
        let (x, y) = e.position();
        assert!(close(x, 0.0) && close(y, 0.25), "entered bar at ({x}, {y})");
    }
    // A diagonal move keeps its free x component and drops the blocked y one.
    e.step(&[1.0, -1.0]);
    let (x, y) = e.position();
    assert!(close(x, 0.1) && close(y, 0.25), "({x}, {y})");
}

#[test]
fn bar_blocks_sideways_move() {
    let mut e = env();
    e.reset_to(-0.5, 0.1, 0.0).expect("free start");
    for _ in 0..4 {
        e.step(&[1.0, 0.0]);
    }
    let (x, y) = e.position();
    assert!(close(x, -0.4) && close(y, 0.1), "({x}, {y})");
}

#[test]
fn jamming_outside_slot_freezes_tool_and_prevents_success() {
    let mut e = env();
    e.reset_to(0.5, -0.45, 0.0).expect("free start");
    e.step(&[0.0, -1.0]);
    let out = e.step(&[0.0, -1.0]);
    assert_eq!(out.obs[3], 1.0, "tool should jam on the floor");
    assert!(close(out.obs[1], -0.6) && close(out.obs[0], 0.5));
    let frozen = out.obs.clone();
    let mut last = out;
    for _ in 2..e.max_steps() {
        last = e.step(&[-1.0, 1.0]);
        assert_eq!(last.obs, frozen);
        assert!(!last.success && last.reward == 0.0 && !last.terminated);
    }
    assert!(last.truncated, "a jammed episode runs until time-out");
}

#[test]
fn jam_is_judged_at_the_floor_crossing_not_the_end_point() {
    let mut e = env();
    // From (0.1, -0.55) the move (-1, -1) ends at x = 0.0 (over the slot) but
    // crosses y = -0.6 at x = 0.05, outside the 0.03 half width.
    e.reset_to(0.1, -0.55, 0.0).expect("free start");
    let out = e.step(&[-1.0, -1.0]);
    assert!(e.is_jammed());
    assert!(
        close(out.obs[0], 0.05) && close(out.obs[1], -0.6),
        "{:?}",
        out.obs
    );
}

#[test]
fn insertion_gives_reward_then_terminates_next_step() {
    let mut e = SlotInsert::new(SlotInsertConfig {
        end_one_step_after_success: true,
        ..Default::default()
    })
    .expect("valid");
    e.reset_to(0.01, -0.45, 0.0).expect("free start");
    let rewards: Vec<_> = (0..2).map(|_| e.step(&[0.0, -1.0])).collect();
    assert!(rewards.iter().all(|o| o.reward == 0.0 && !o.success));
    let hit = e.step(&[0.5, -1.0]);
    assert!(
        hit.success && hit.reward == 1.0 && !hit.terminated,
        "{hit:?}"
    );
    assert!(close(hit.obs[0], 0.03), "slot walls bound x: {:?}", hit.obs);
    let next = e.step(&[0.0, -1.0]);
    assert!(
        next.terminated && next.reward == 0.0 && next.success,
        "{next:?}"
    );
}

#[test]
fn insertion_terminates_on_success_step_by_default() {
    let mut e = env();
    e.reset_to(0.0, -0.45, 0.0).expect("free start");
    let outs: Vec<_> = (0..3).map(|_| e.step(&[0.0, -1.0])).collect();
    assert!(outs[2].terminated && outs[2].reward == 1.0, "{:?}", outs[2]);
    assert!(!outs[1].terminated);
}

#[test]
fn time_out_gives_truncated_only_at_max_steps() {
    let mut e = env();
    e.reset(3);
    for t in 1..=e.max_steps() {
        let out = e.step(&[0.0, 0.0]);
        assert_eq!(out.truncated, t == e.max_steps(), "t = {t}");
        assert!(!out.terminated);
    }
}

#[test]
fn nan_and_large_actions_are_clipped() {
    let mut e = env();
    e.reset_to(0.5, 0.5, 0.0).expect("free start");
    let out = e.step(&[f32::NAN, 7.0]);
    assert!(
        close(out.obs[0], 0.5) && close(out.obs[1], 0.6),
        "{:?}",
        out.obs
    );
}

#[test]
fn config_rejects_step_longer_than_bar_is_thick() {
    let cfg = SlotInsertConfig {
        step_size: 0.3,
        ..Default::default()
    };
    let err = SlotInsert::new(cfg).expect_err("must fail");
    assert!(err.to_string().contains("step_size"), "{err}");
    let mut e = env();
    let before = e.reset(1);
    assert!(e.reset_to(0.0, 0.1, 0.0).is_err(), "start inside bar");
    assert!(e.reset_to(0.0, -0.7, 0.3).is_err(), "start below the floor");
    assert_eq!(
        e.step(&[0.0, 0.0]).obs,
        before,
        "a rejected reset_to keeps the episode"
    );
}
