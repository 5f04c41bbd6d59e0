//! How episodes are written as datasets: the cameras a dataset records and their frames,
//! rendered by replaying an episode (the playtable's state features are
//! [`crate::env::Playtable`]'s and re-exported here). Play data (`disco play`) and
//! recorded rollouts (`disco eval --record`, teacher datasets) share it, so the rollout engine
//! depends on this, not on the play-data command.

use anyhow::{bail, Result};
use disco_data::{DatasetSpec, FeatureSpec, ImageView};
/// The camera enum is the simulator's; re-exported where datasets name their cameras.
pub use disco_sim::render::CameraKind;
use disco_sim::render::RgbImage;
use disco_sim::{Proprio, ResetState, SceneObs, ACTION_DIM};

use crate::env::{replay, CameraView, EnvSpec, Environment, Playtable};

/// The playtable's dataset layout lives with the playtable environment; re-exported where
/// datasets are written.
pub use crate::env::playtable::{
    segment_labels, state_spec, ACTION_NAMES, PLAYTABLE_ROBOT_TYPE, PROPRIO_NAMES, SCENE_NAMES,
};

/// Largest image side `--camera`/`--image-size` accept.
pub const MAX_IMAGE_SIZE: usize = 1024;

/// One entry of `--camera`: a camera name, optionally with `:N` for an N × N image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CameraRequest {
    pub kind: CameraKind,
    pub size: Option<usize>,
}

fn parse_size(s: &str, what: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=MAX_IMAGE_SIZE).contains(&n) => Ok(n),
        _ => Err(format!(
            "{what} '{s}' must be a whole number of pixels from 1 to {MAX_IMAGE_SIZE}"
        )),
    }
}

/// Parses one `--camera` entry: `static`, `gripper`, `static:128`, ...
pub fn parse_camera_request(s: &str) -> std::result::Result<CameraRequest, String> {
    let (name, size) = match s.split_once(':') {
        Some((n, size)) => (n, Some(parse_size(size, "image size")?)),
        None => (s, None),
    };
    let kind = name.parse::<CameraKind>()?;
    Ok(CameraRequest { kind, size })
}

/// Parses `--image-size`.
pub fn parse_image_size(s: &str) -> std::result::Result<usize, String> {
    parse_size(s, "image size")
}

/// A camera to render, with its square image size in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlayCamera {
    pub kind: CameraKind,
    pub size: usize,
}

impl From<PlayCamera> for CameraView {
    fn from(c: PlayCamera) -> Self {
        CameraView::of(c.kind, c.size)
    }
}

/// The cameras of `--camera` entries: each at its own `:N`, else at `image_size`, else at
/// CALVIN's size. A camera listed twice, or `image_size` without cameras, is an error.
pub fn resolve_cameras(
    requests: &[CameraRequest],
    image_size: Option<usize>,
) -> Result<Vec<PlayCamera>> {
    if requests.is_empty() && image_size.is_some() {
        bail!("--image-size needs --camera (static, gripper or both)");
    }
    let mut out: Vec<PlayCamera> = Vec::new();
    for r in requests {
        if out.iter().any(|c| c.kind == r.kind) {
            bail!("--camera lists '{}' twice", r.kind.name());
        }
        out.push(PlayCamera {
            kind: r.kind,
            size: r.size.or(image_size).unwrap_or(r.kind.default_size()),
        });
    }
    Ok(out)
}

/// The dataset spec of play data with these cameras: [`state_spec`] plus one image feature
/// per camera, in the order given.
pub fn play_spec(cameras: &[PlayCamera]) -> DatasetSpec {
    let views: Vec<CameraView> = cameras.iter().map(|&c| c.into()).collect();
    with_cameras(state_spec(), &Playtable::SPEC, &views)
}

/// `spec` plus one image feature per camera of `env`, in the order given: how every dataset
/// of rendered frames (play data, recorded rollouts) stores them, as LeRobot's
/// `observation.images.<camera>`.
pub(crate) fn with_cameras(
    spec: DatasetSpec,
    env: &EnvSpec,
    cameras: &[CameraView],
) -> DatasetSpec {
    cameras.iter().fold(spec, |spec, c| {
        let name = format!("observation.images.{}", env.cameras[c.index]);
        spec.with_feature(FeatureSpec::image(name, c.size, c.size))
    })
}

/// Renders `cameras` at every frame of a playtable episode recorded from `reset`, by replaying
/// its `action`s in a fresh playtable ([`render_views`]): each replayed state is checked to
/// equal the recorded `proprio` and `scene` bit for bit, and `frame(t, views)` gets every
/// camera's view before action `t` is applied, as the state columns are observed. Used for play
/// data, whose episodes follow scripted skills rather than a task.
pub(crate) fn render_replayed(
    what: &str,
    reset: &ResetState,
    proprio: &[Proprio],
    scene: &[SceneObs],
    action: &[[f32; ACTION_DIM]],
    cameras: &[PlayCamera],
    frame: impl FnMut(usize, &[ImageView<'_>]) -> Result<()>,
) -> Result<()> {
    if proprio.len() != action.len() || scene.len() != action.len() {
        bail!(
            "{what}: {} proprio and {} scene states recorded for {} actions",
            proprio.len(),
            scene.len(),
            action.len()
        );
    }
    let frames: Vec<f32> = proprio
        .iter()
        .zip(scene)
        .flat_map(|(p, s)| p.0.iter().chain(&s.0).copied())
        .collect();
    let views: Vec<CameraView> = cameras.iter().map(|&c| c.into()).collect();
    render_views(
        what,
        Playtable::from_reset(reset, None),
        &frames,
        action.as_flattened(),
        &views,
        frame,
    )
}

/// Renders `cameras` at every frame of an episode of `env` (from its start) by replaying
/// `actions` ([`crate::env::replay`], checking the recorded `frames` bit for bit): `frame(t,
/// views)` gets every camera's view before action `t` is applied. Simulating costs ~0.1 ms a
/// frame against 1–6 ms of rendering, so replaying is cheap next to rendering, and the
/// recording run never has to keep frames. Play data and teacher datasets both render through
/// it, so they render alike.
pub(crate) fn render_views<E: Environment>(
    what: &str,
    env: E,
    frames: &[f32],
    actions: &[f32],
    cameras: &[CameraView],
    mut frame: impl FnMut(usize, &[ImageView<'_>]) -> Result<()>,
) -> Result<()> {
    let mut renderer = E::Renderer::default();
    let mut images: Vec<RgbImage> = cameras
        .iter()
        .map(|c| RgbImage::new(c.size, c.size))
        .collect();
    replay(what, env, frames, actions, |t, env| {
        for (&c, image) in cameras.iter().zip(&mut images) {
            env.render(c, &mut renderer, &mut image.rgb);
        }
        let views: Vec<ImageView> = images.iter().map(RgbImage::view).collect();
        frame(t, &views)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_arguments_resolve_to_sizes() {
        let req = |s: &str| parse_camera_request(s).unwrap();
        let cams = resolve_cameras(&[req("static"), req("gripper")], None).unwrap();
        assert_eq!(
            cams,
            [
                PlayCamera {
                    kind: CameraKind::Static,
                    size: 200
                },
                PlayCamera {
                    kind: CameraKind::Gripper,
                    size: 84
                }
            ]
        );
        let cams = resolve_cameras(&[req("gripper"), req("static:128")], Some(64)).unwrap();
        assert_eq!(
            cams.iter().map(|c| (c.kind, c.size)).collect::<Vec<_>>(),
            [(CameraKind::Gripper, 64), (CameraKind::Static, 128)]
        );
        assert!(resolve_cameras(&[], None).unwrap().is_empty());
        assert!(resolve_cameras(&[], Some(32)).is_err());
        assert!(resolve_cameras(&[req("static"), req("static:8")], None).is_err());
        for bad in [
            "",
            "wrist",
            "static:",
            "static:-1",
            "static:1025",
            "static:x",
        ] {
            assert!(parse_camera_request(bad).is_err(), "{bad}");
        }
        let spec = play_spec(&cams);
        assert_eq!(spec.features.len(), 5);
        assert_eq!(
            spec.feature("observation.images.static").unwrap().dim,
            128 * 128 * 3
        );
        assert_eq!(play_spec(&[]), state_spec());
    }
}
