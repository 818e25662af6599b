//! The implausible generations' view: a camera that drifts and turns, an object that
//! changes colour and size as the video plays.

use super::*;

/// How an implausible video departs from the scene, frame by frame: a camera that drifts
/// and turns, an object that changes colour and size. Drawn whatever the video's
/// plausibility, so that every video of a seed draws the same numbers after it.
pub(super) struct Distortion {
    plausibility: Plausibility,
    /// The front camera's pose at the start.
    pub(super) camera: ([f64; 3], [f64; 9]),
    cam_drift: [f64; 3],
    cam_turn: f64,
    morph_geoms: Vec<usize>,
    morph_rgb: [f32; 3],
    morph_scale: f32,
    base_rgb: [f32; 3],
}

impl Distortion {
    pub(super) fn draw(env: &Env, spec: &SceneSpec, plausibility: Plausibility, rng: &mut SimRng) -> Self {
        let cam = env.model().name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_CAMERA, "front").unwrap_or(0);
        let (cam_pos0, cam_xmat0) = (env.data().cam_xpos()[cam], env.data().cam_xmat()[cam]);
        let cam_drift = [
            rng.uniform(0.08, 0.16) * if rng.chance(0.5) { 1.0 } else { -1.0 },
            rng.uniform(-0.06, 0.06),
            rng.uniform(-0.05, 0.05),
        ];
        let cam_turn = rng.uniform(-0.18, 0.18);
        let morph_geoms: Vec<usize> = match (plausibility, spec.target) {
            (Plausibility::Morphs, Some(t)) => {
                let body =
                    env.model().name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_BODY, &spec.objects[t].body_name());
                let gb = env.model().geom_bodyid();
                (0..gb.len()).filter(|&g| Some(gb[g] as usize) == body).collect()
            }
            _ => Vec::new(),
        };
        let morph_rgb = [rng.unit() as f32, rng.unit() as f32, rng.unit() as f32];
        let morph_scale = if rng.chance(0.5) { rng.uniform(0.55, 0.7) } else { rng.uniform(1.3, 1.5) } as f32;
        let base_rgb = spec.target_object().map(|o| o.rgb.map(|v| v as f32)).unwrap_or([0.5; 3]);
        Distortion {
            plausibility,
            camera: (cam_pos0, cam_xmat0),
            cam_drift,
            cam_turn,
            morph_geoms,
            morph_rgb,
            morph_scale,
            base_rgb,
        }
    }

    /// The view of frame `k` of `frames`.
    pub(super) fn at(&self, k: u32, frames: u32) -> ViewTweaks {
        let (cam_pos0, cam_xmat0) = self.camera;
        let (cam_drift, cam_turn, plausibility) = (self.cam_drift, self.cam_turn, self.plausibility);
        let (morph_geoms, morph_rgb, morph_scale, base_rgb) =
            (&self.morph_geoms, self.morph_rgb, self.morph_scale, self.base_rgb);
        let s = min_jerk(f64::from(k) / f64::from((frames - 1).max(1)));
        let mut tweaks = ViewTweaks::default();
        if plausibility == Plausibility::CameraMoves {
            let pos = lerp3(
                cam_pos0,
                [cam_pos0[0] + cam_drift[0], cam_pos0[1] + cam_drift[1], cam_pos0[2] + cam_drift[2]],
                s,
            );
            tweaks.camera = Some((pos, rotate_z(&cam_xmat0, cam_turn * s)));
        }
        if !morph_geoms.is_empty() {
            let m = ((f64::from(k) / f64::from(frames - 1) - 0.3) / 0.7).clamp(0.0, 1.0) as f32;
            let rgb = [0, 1, 2].map(|i| base_rgb[i] + (morph_rgb[i] - base_rgb[i]) * m);
            tweaks.geoms = morph_geoms
                .iter()
                .map(|&g| (g, [rgb[0], rgb[1], rgb[2], 1.0], 1.0 + (morph_scale - 1.0) * m))
                .collect();
        }
        tweaks
    }
}
