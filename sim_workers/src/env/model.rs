//! The compiled scene model: MJCF in, and the ids of the bodies, joints and sites the
//! environment drives.

use mujoco_rs::prelude::*;

use crate::error::SimError;
use crate::scene::{self, SceneSpec};

/// Where the environment's bodies, joints and sites are in the compiled model.
pub(super) struct Ids {
    pub(super) arm_qpos: [usize; 5],
    pub(super) arm_dof: [usize; 5],
    pub(super) finger_qpos: [usize; 2],
    pub(super) ee_site: usize,
    pub(super) objects: Vec<usize>,
    pub(super) object_qpos: Vec<usize>,
    pub(super) object_dof: Vec<usize>,
    pub(super) drawer_q: usize,
    pub(super) door_q: usize,
    pub(super) button_q: usize,
    pub(super) fixture_dof: [usize; 3],
    pub(super) spill_mocap: Vec<usize>,
    pub(super) tracked: Vec<(String, usize)>,
}

/// The id of element `name` of `kind` (`label` in the error).
pub(super) fn id(model: &MjModel, kind: MjtObjBase, label: &'static str, name: &str) -> Result<usize, SimError> {
    model.name_to_id(kind, name).ok_or_else(|| SimError::MissingElement { kind: label, name: name.to_string() })
}

/// Where joint `joint`'s position is in qpos.
fn qpos_of(model: &MjModel, joint: &str) -> Result<usize, SimError> {
    let j = id(model, MjtObjBase::mjOBJ_JOINT, "joint", joint)?;
    Ok(model.jnt_qposadr()[j] as usize)
}

/// Where joint `joint`'s velocity is in qvel.
fn dof_of(model: &MjModel, joint: &str) -> Result<usize, SimError> {
    let j = id(model, MjtObjBase::mjOBJ_JOINT, "joint", joint)?;
    Ok(model.jnt_dofadr()[j] as usize)
}

impl Ids {
    /// Finds them for `spec`'s model.
    pub(super) fn find(model: &MjModel, spec: &SceneSpec) -> Result<Self, SimError> {
        let joints = ["j1", "j2", "j3", "j4", "j5"];
        let mut arm_qpos = [0; 5];
        let mut arm_dof = [0; 5];
        for (k, j) in joints.iter().enumerate() {
            arm_qpos[k] = qpos_of(model, j)?;
            arm_dof[k] = dof_of(model, j)?;
        }
        let objects = spec
            .objects
            .iter()
            .map(|o| id(model, MjtObjBase::mjOBJ_BODY, "body", &o.body_name()))
            .collect::<Result<Vec<_>, _>>()?;
        let object_qpos = spec.objects.iter().map(|o| qpos_of(model, &o.body_name())).collect::<Result<Vec<_>, _>>()?;
        let object_dof = spec.objects.iter().map(|o| dof_of(model, &o.body_name())).collect::<Result<Vec<_>, _>>()?;
        let (nx, ny) = scene::SPILL_CELLS;
        let mut spill_mocap = Vec::new();
        for i in 0..nx * ny {
            let b = id(model, MjtObjBase::mjOBJ_BODY, "body", &format!("spill_{i}"))?;
            spill_mocap.push(model.body_mocapid()[b] as usize);
        }
        let mut tracked = Vec::new();
        for name in spec.objects.iter().filter(|o| o.on_table).map(|o| o.body_name()).chain(
            ["drawer", "door", "button", "hand", "finger_l", "finger_r", "link2", "link3", "link4"].map(String::from),
        ) {
            let b = id(model, MjtObjBase::mjOBJ_BODY, "body", &name)?;
            tracked.push((name, b));
        }
        Ok(Ids {
            arm_qpos,
            arm_dof,
            finger_qpos: [qpos_of(model, "finger_l")?, qpos_of(model, "finger_r")?],
            ee_site: id(model, MjtObjBase::mjOBJ_SITE, "site", "ee")?,
            objects,
            object_qpos,
            object_dof,
            drawer_q: qpos_of(model, "drawer")?,
            door_q: qpos_of(model, "door")?,
            button_q: qpos_of(model, "button")?,
            fixture_dof: [dof_of(model, "drawer")?, dof_of(model, "door")?, dof_of(model, "button")?],
            spill_mocap,
            tracked,
        })
    }
}

/// Compiles MJCF text; `what` names the model in the error.
pub fn compile(xml: &str, what: &str) -> Result<MjModel, SimError> {
    MjModel::from_xml_string(xml).map_err(|e| SimError::Model { what: what.to_string(), message: e.to_string() })
}

/// Loads an MJCF file, for example to check a hand-edited scene.
pub fn load_mjcf(path: &std::path::Path) -> Result<MjModel, SimError> {
    let xml = std::fs::read_to_string(path)
        .map_err(|e| SimError::ModelFile { path: path.to_path_buf(), message: e.to_string() })?;
    MjModel::from_xml_string(&xml).map_err(|e| SimError::ModelFile { path: path.to_path_buf(), message: e.to_string() })
}
