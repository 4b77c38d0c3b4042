//! Environment steps collected for `PushTransitions`, and the camera images of a pixel
//! agent's observations.

use std::collections::HashMap;

use crate::error::{ClientError, Result};
use crate::pb;
use crate::tensor::{bool_tensor, f32_tensor, i64_tensor, u8_tensor};

/// A camera of a pixel agent: its name and the `[H, W, C]` shape of its uint8 images.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Camera {
    /// Camera name (a key of the images `TensorMap`s).
    pub name: String,
    /// Image shape `[H, W, C]`, row-major, channels last.
    pub shape: [usize; 3],
}

impl Camera {
    /// Bytes of one image.
    pub fn bytes(&self) -> usize {
        self.shape.iter().product()
    }

    /// The cameras of an agent (`AgentInfo.image_specs`), in its feature order; empty for an
    /// agent of state observations.
    pub fn of(info: &pb::AgentInfo) -> Result<Vec<Camera>> {
        info.image_specs
            .iter()
            .map(|spec| match spec.shape.as_slice() {
                [-1, h, w, c] if *h > 0 && *w > 0 && *c > 0 => Ok(Camera {
                    name: spec.name.clone(),
                    shape: [*h as usize, *w as usize, *c as usize],
                }),
                other => Err(ClientError::InvalidInput(format!(
                    "image_specs[{}].shape: expected [-1, H, W, C], got {other:?}",
                    spec.name
                ))),
            })
            .collect()
    }
}

/// The `TensorMap` of `rows` images per camera: `views[i]` holds camera i's images,
/// `[rows, H, W, C]` back to back. For `ActRequest.images` (one row per `obs` row) and
/// `Episode.images` (T + 1 rows).
pub fn image_map(cameras: &[Camera], views: &[&[u8]], rows: usize) -> Result<pb::TensorMap> {
    check_views(cameras, views, rows)?;
    let mut tensors = HashMap::with_capacity(cameras.len());
    for (cam, data) in cameras.iter().zip(views) {
        let [h, w, c] = cam.shape.map(|d| d as i64);
        tensors.insert(cam.name.clone(), u8_tensor(data, &[rows as i64, h, w, c]));
    }
    Ok(pb::TensorMap { tensors })
}

/// Checks that `views` holds `rows` images of each camera, in `cameras` order.
fn check_views(cameras: &[Camera], views: &[&[u8]], rows: usize) -> Result<()> {
    if views.len() != cameras.len() {
        return Err(ClientError::InvalidInput(format!(
            "images: expected one array per camera ({}), got {}",
            cameras.len(),
            views.len()
        )));
    }
    for (cam, data) in cameras.iter().zip(views) {
        if data.len() != rows * cam.bytes() {
            return Err(ClientError::InvalidInput(format!(
                "images[{}]: expected {rows} x {:?} = {} bytes, got {}",
                cam.name,
                cam.shape,
                rows * cam.bytes(),
                data.len()
            )));
        }
    }
    Ok(())
}

/// N environment steps, possibly from several environments, in the column layout of
/// `PushTransitionsRequest`. Steps of one environment must be in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Transitions {
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Environment of each step, `[N]`.
    pub env_ids: Vec<i64>,
    /// Observation before each step, `[N, obs_dim]`.
    pub obs: Vec<f32>,
    /// Executed action, `[N, act_dim]`.
    pub actions: Vec<f32>,
    /// Reward, `[N]`.
    pub rewards: Vec<f32>,
    /// Terminal state reached, `[N]`.
    pub terminated: Vec<bool>,
    /// Episode cut by a time limit, `[N]`.
    pub truncated: Vec<bool>,
    /// Observation after each step, `[N, obs_dim]`.
    pub next_obs: Vec<f32>,
    /// A pixel agent's cameras (empty: state observations).
    pub cameras: Vec<Camera>,
    /// Per camera, the images of each step's `obs`, `[N, H, W, C]`.
    pub images: Vec<Vec<u8>>,
    /// Per camera, the images of `next_obs` of the steps that end an episode (terminated
    /// or truncated), in order, `[E, H, W, C]`.
    pub final_images: Vec<Vec<u8>>,
}

impl Transitions {
    /// No steps yet, for the given dimensions.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }

    /// No steps yet, for a pixel agent with `cameras` ([`Camera::of`]): each step also takes
    /// its images ([`Transitions::push_images`]).
    pub fn with_cameras(obs_dim: usize, act_dim: usize, cameras: Vec<Camera>) -> Self {
        let n = cameras.len();
        Self {
            obs_dim,
            act_dim,
            cameras,
            images: vec![Vec::new(); n],
            final_images: vec![Vec::new(); n],
            ..Default::default()
        }
    }

    /// The images of the step last appended: `views` (one image per camera) of its `obs`
    /// and, exactly when the step ends an episode, `final_views` of its `next_obs` (the
    /// next observation of any other step is its env's next `obs`, sent with that step).
    pub fn push_images(&mut self, views: &[&[u8]], final_views: Option<&[&[u8]]>) -> Result<()> {
        let Some(i) = self.len().checked_sub(1) else {
            return Err(ClientError::InvalidInput(
                "images: no step to attach them to (push_step first)".into(),
            ));
        };
        let Some(first) = self.cameras.first() else {
            return Err(ClientError::InvalidInput(
                "images: these transitions have no cameras (Transitions::with_cameras)".into(),
            ));
        };
        let cams = self.cameras.len();
        if self.images.len() != cams || self.final_images.len() != cams {
            return Err(ClientError::InvalidInput(format!(
                "images: expected one buffer per camera ({cams}) in images and final_images"
            )));
        }
        if self.images[0].len() != i * first.bytes() {
            return Err(ClientError::InvalidInput(format!(
                "images: step {i} has them already, or an earlier step has none"
            )));
        }
        let ends = self.terminated[i] || self.truncated[i];
        if ends != final_views.is_some() {
            let want = if ends { "given" } else { "None" };
            return Err(ClientError::InvalidInput(format!(
                "final_images: expected {want} for step {i} (terminated {}, truncated {})",
                self.terminated[i], self.truncated[i]
            )));
        }
        // Checked in full before anything is kept.
        check_views(&self.cameras, views, 1)?;
        if let Some(f) = final_views {
            check_views(&self.cameras, f, 1)?;
        }
        for (c, view) in views.iter().enumerate() {
            self.images[c].extend_from_slice(view);
        }
        for (c, view) in final_views.unwrap_or_default().iter().enumerate() {
            self.final_images[c].extend_from_slice(view);
        }
        Ok(())
    }

    /// Steps that end an episode (terminated or truncated).
    fn ends(&self) -> usize {
        let pairs = self.terminated.iter().zip(&self.truncated);
        pairs.filter(|(t, u)| **t || **u).count()
    }

    /// Appends one step. Lengths are checked by [`Transitions::validate`] (and by `push`).
    #[allow(clippy::too_many_arguments)]
    pub fn push_step(
        &mut self,
        env_id: i64,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        terminated: bool,
        truncated: bool,
        next_obs: &[f32],
    ) {
        self.env_ids.push(env_id);
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(action);
        self.rewards.push(reward);
        self.terminated.push(terminated);
        self.truncated.push(truncated);
        self.next_obs.extend_from_slice(next_obs);
    }

    /// Steps held.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// No steps held.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Checks that every column holds N rows of the right width.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let cols = [
            ("env_ids", self.env_ids.len(), n),
            ("obs", self.obs.len(), n * self.obs_dim),
            ("actions", self.actions.len(), n * self.act_dim),
            ("terminated", self.terminated.len(), n),
            ("truncated", self.truncated.len(), n),
            ("next_obs", self.next_obs.len(), n * self.obs_dim),
        ];
        for (name, got, want) in cols {
            if got != want {
                return Err(ClientError::InvalidInput(format!(
                    "transitions.{name}: expected {want} values for {n} steps, got {got}"
                )));
            }
        }
        let cams = self.cameras.len();
        if self.images.len() != cams || self.final_images.len() != cams {
            return Err(ClientError::InvalidInput(format!(
                "transitions.images: expected one buffer per camera ({cams}), got {} and {}",
                self.images.len(),
                self.final_images.len()
            )));
        }
        let e = self.ends();
        for (c, cam) in self.cameras.iter().enumerate() {
            let cols = [
                ("images", self.images[c].len(), n, "steps"),
                (
                    "final_images",
                    self.final_images[c].len(),
                    e,
                    "steps that end an episode",
                ),
            ];
            for (name, got, rows, what) in cols {
                if got != rows * cam.bytes() {
                    return Err(ClientError::InvalidInput(format!(
                        "transitions.{name}[{}]: expected {} bytes for {rows} {what}, got {got}",
                        cam.name,
                        rows * cam.bytes()
                    )));
                }
            }
        }
        Ok(())
    }

    /// The request for `(session, seq_no)`; call [`Transitions::validate`] first.
    pub fn to_request(
        &self,
        agent_id: &str,
        session: &str,
        seq_no: u64,
    ) -> pb::PushTransitionsRequest {
        let n = self.len() as i64;
        let (o, a) = (self.obs_dim as i64, self.act_dim as i64);
        pb::PushTransitionsRequest {
            agent_id: agent_id.to_string(),
            session: session.to_string(),
            seq_no,
            env_ids: Some(i64_tensor(&self.env_ids, &[n])),
            obs: Some(f32_tensor(&self.obs, &[n, o])),
            actions: Some(f32_tensor(&self.actions, &[n, a])),
            rewards: Some(f32_tensor(&self.rewards, &[n])),
            terminated: Some(bool_tensor(&self.terminated, &[n])),
            truncated: Some(bool_tensor(&self.truncated, &[n])),
            next_obs: Some(f32_tensor(&self.next_obs, &[n, o])),
            images: self.image_map(&self.images, n as usize),
            final_images: self.image_map(&self.final_images, self.ends()),
            ..Default::default()
        }
    }

    /// `images` (per camera, `rows` images) as a `TensorMap`; None without cameras or rows
    /// (the server takes an absent `final_images` for a push that ends no episode).
    fn image_map(&self, images: &[Vec<u8>], rows: usize) -> Option<pb::TensorMap> {
        if self.cameras.is_empty() || rows == 0 {
            return None;
        }
        let views: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
        image_map(&self.cameras, &views, rows).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::to_bool;

    #[test]
    fn steps_become_columns() {
        let mut t = Transitions::new(2, 1);
        t.push_step(0, &[1.0, 2.0], &[0.5], 0.0, false, false, &[3.0, 4.0]);
        t.push_step(0, &[3.0, 4.0], &[0.5], 1.0, true, false, &[5.0, 6.0]);
        t.validate().unwrap();
        let req = t.to_request("a", "s", 9);
        assert_eq!(req.obs.as_ref().unwrap().shape, vec![2, 2]);
        assert_eq!(req.seq_no, 9);
        assert_eq!(
            to_bool(req.terminated.as_ref().unwrap()).unwrap(),
            vec![false, true]
        );
    }

    fn cams() -> Vec<Camera> {
        let cam = |name: &str, shape| Camera {
            name: name.into(),
            shape,
        };
        vec![cam("front", [2, 2, 3]), cam("wrist", [1, 2, 1])]
    }

    #[test]
    fn images_go_with_their_steps_and_final_images_with_the_ends() {
        let mut t = Transitions::with_cameras(1, 1, cams());
        let (front, wrist) = ([7u8; 12], [9u8; 2]);
        t.push_step(0, &[1.0], &[0.5], 0.0, false, false, &[2.0]);
        t.push_images(&[&front, &wrist], None).unwrap();
        t.push_step(0, &[2.0], &[0.5], 1.0, true, false, &[3.0]);
        t.push_images(&[&front, &wrist], Some(&[&[1u8; 12], &[2u8; 2]]))
            .unwrap();
        t.validate().unwrap();
        let req = t.to_request("a", "s", 0);
        let images = &req.images.as_ref().unwrap().tensors;
        assert_eq!(images["front"].shape, vec![2, 2, 2, 3]);
        assert_eq!(images["wrist"].data, vec![9u8; 4]);
        let finals = &req.final_images.as_ref().unwrap().tensors;
        assert_eq!(finals["front"].shape, vec![1, 2, 2, 3]);
        assert_eq!(finals["wrist"].data, vec![2u8; 2]);
    }

    #[test]
    fn bad_images_are_refused_and_keep_nothing() {
        let mut t = Transitions::with_cameras(1, 1, cams());
        let err = t.push_images(&[&[0u8; 12], &[0u8; 2]], None).unwrap_err();
        assert!(err.to_string().contains("no step"), "{err}");
        t.push_step(0, &[1.0], &[0.5], 0.0, false, true, &[2.0]);
        let err = t.push_images(&[&[0u8; 12], &[0u8; 2]], None).unwrap_err();
        assert!(
            err.to_string().contains("final_images: expected given"),
            "{err}"
        );
        let short = t
            .push_images(&[&[0u8; 12], &[0u8; 1]], Some(&[&[0u8; 12], &[0u8; 2]]))
            .unwrap_err();
        assert!(
            short
                .to_string()
                .contains("images[wrist]: expected 1 x [1, 2, 1] = 2 bytes, got 1"),
            "{short}"
        );
        assert!(t.images.iter().all(Vec::is_empty), "nothing kept");
        let err = t.validate().unwrap_err().to_string();
        assert!(
            err.contains("transitions.images[front]: expected 12 bytes"),
            "{err}"
        );
        let err = Transitions::new(1, 1)
            .push_images(&[], None)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no step") || err.contains("no cameras"),
            "{err}"
        );
    }

    #[test]
    fn cameras_come_from_the_image_specs() {
        let spec = |name: &str, shape: Vec<i64>| pb::TensorSpec {
            name: name.into(),
            shape,
            ..Default::default()
        };
        let mut info = pb::AgentInfo {
            image_specs: vec![spec("front", vec![-1, 96, 96, 3])],
            ..Default::default()
        };
        assert_eq!(Camera::of(&info).unwrap()[0].shape, [96, 96, 3]);
        info.image_specs.push(spec("wrist", vec![96, 96]));
        let err = Camera::of(&info).unwrap_err().to_string();
        assert!(err.contains("image_specs[wrist].shape"), "{err}");
    }

    #[test]
    fn ragged_columns_are_refused() {
        let mut t = Transitions::new(2, 1);
        t.push_step(0, &[1.0], &[0.5], 0.0, false, false, &[3.0, 4.0]);
        let err = t.validate().unwrap_err().to_string();
        assert!(err.contains("transitions.obs: expected 2 values"), "{err}");
    }
}
