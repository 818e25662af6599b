//! The expert's plans: for each motion family, the waypoints that solve a task from a
//! state of its scene, and the point where the task's motion starts. A function of the
//! scene and a few numbers of its state, so that the environment (which measures how close
//! a rollout comes to that point) and the operators (which follow the plans) both read it
//! without depending on each other.

use crate::scene::{self, DOOR_WIDTH, FIXTURE_DEPTH, HANDLE_STANDOFF, SceneSpec};
use crate::suite::{Family, Shape};

/// One target of the expert's plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Grip-centre position.
    pub pos: [f64; 3],
    /// Gripper yaw.
    pub yaw: f64,
    /// Gripper command while moving to it.
    pub closed: bool,
    /// How close the measured grip centre must come, metres.
    pub tol: f64,
    /// Control steps to hold once reached (to let the gripper close, say).
    pub hold: u32,
}

fn wp(pos: [f64; 3], yaw: f64, closed: bool) -> Waypoint {
    Waypoint { pos, yaw, closed, tol: 0.012, hold: 0 }
}

fn held(mut w: Waypoint, hold: u32) -> Waypoint {
    w.hold = hold;
    w
}

fn loose(mut w: Waypoint, tol: f64) -> Waypoint {
    w.tol = tol;
    w
}

/// Wraps an angle into (-pi/2, pi/2], the symmetry of a parallel grasp.
fn grasp_yaw(a: f64) -> f64 {
    let mut y = a;
    while y > std::f64::consts::FRAC_PI_2 {
        y -= std::f64::consts::PI;
    }
    while y <= -std::f64::consts::FRAC_PI_2 {
        y += std::f64::consts::PI;
    }
    y
}

fn quat_yaw(q: &[f64; 4]) -> f64 {
    (2.0 * (q[0] * q[3] + q[1] * q[2])).atan2(1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))
}

/// Rotates a vector of the door's frame (hinge axis pointing down) by the door angle.
fn door_point(hinge: [f64; 2], theta: f64, local: [f64; 2]) -> [f64; 2] {
    let (s, c) = theta.sin_cos();
    [hinge[0] + local[0] * c + local[1] * s, hinge[1] - local[0] * s + local[1] * c]
}

/// Plans the waypoints that solve the task of `spec` from a state: the fixtures' joint
/// positions (drawer, door, button; [`crate::Env::fixture_state`]) and the pose of the
/// task's object (position, quaternion), if it has one.
// Over 80 lines: one match arm per task family, each arm that family's whole plan.
pub fn plan_of(
    spec: &SceneSpec,
    fixtures: (f64, f64, f64),
    target_pose: Option<([f64; 3], [f64; 4])>,
) -> Vec<Waypoint> {
    let f = &spec.fixtures;
    let (drawer_q, door_q, _) = fixtures;
    let obj = spec.target.and_then(|i| Some((spec.objects.get(i)?, target_pose?)));
    let mut w = Vec::new();
    let grasp = |w: &mut Vec<Waypoint>, pos: [f64; 3], yaw: f64, h: f64| -> f64 {
        let z = (pos[2] + 0.004).max(0.026);
        w.push(wp([pos[0], pos[1], z + h.max(0.02) + 0.1], yaw, false));
        w.push(wp([pos[0], pos[1], z], yaw, false));
        w.push(held(wp([pos[0], pos[1], z], yaw, true), 2));
        z
    };
    match spec.family {
        Family::Pick | Family::PickPlace | Family::Wipe => {
            let Some((o, (p, q))) = obj else { return w };
            let yaw = match o.shape {
                Shape::Box => grasp_yaw(quat_yaw(&q)),
                Shape::Sponge => grasp_yaw(quat_yaw(&q) + std::f64::consts::FRAC_PI_2),
                Shape::Mug => grasp_yaw(quat_yaw(&q) + std::f64::consts::FRAC_PI_2),
                Shape::Cylinder | Shape::Bowl => 0.0,
            };
            let h = o.half_height();
            let z = grasp(&mut w, p, yaw, h);
            match spec.family {
                Family::Pick => w.push(wp([p[0], p[1], z + 0.12], yaw, true)),
                Family::PickPlace => {
                    let m = spec.mat;
                    w.push(loose(wp([p[0], p[1], z + 0.12], yaw, true), 0.03));
                    w.push(loose(wp([m[0], m[1], z + 0.12], yaw, true), 0.03));
                    w.push(wp([m[0], m[1], z + 0.008], yaw, true));
                    w.push(held(wp([m[0], m[1], z + 0.008], yaw, false), 1));
                    w.push(wp([m[0], m[1], z + 0.12], yaw, false));
                }
                _ => {
                    // Wipe: carry the sponge to the spill and sweep its rows.
                    let cells = spec.spill_cells();
                    let (nx, ny) = scene::SPILL_CELLS;
                    w.push(loose(wp([p[0], p[1], z + 0.06], yaw, true), 0.03));
                    let Some(first) = cells.first() else { return w };
                    let press = z - 0.004;
                    w.push(loose(wp([first[0] - 0.02, first[1], z + 0.05], yaw, true), 0.03));
                    for r in 0..ny {
                        let (a, b) = (cells[r * nx], cells[r * nx + nx - 1]);
                        let (start, end) =
                            if r % 2 == 0 { (a[0] - 0.02, b[0] + 0.02) } else { (b[0] + 0.02, a[0] - 0.02) };
                        w.push(loose(wp([start, a[1], press], yaw, true), 0.02));
                        w.push(loose(wp([end, a[1], press], yaw, true), 0.02));
                    }
                    w.push(wp([cells[nx * ny - 1][0], cells[nx * ny - 1][1], z + 0.08], yaw, true));
                }
            }
        }
        Family::Push => {
            let Some((o, (p, _))) = obj else { return w };
            let dir = scene::push_direction(&spec.instruction);
            let back = o.footprint() + 0.03;
            let x0 = p[0] - dir * back;
            let z = 0.027;
            // Palm across the push direction: it is narrow that way, and clears tall objects.
            let yaw = std::f64::consts::FRAC_PI_2;
            w.push(wp([x0, p[1], 0.12], yaw, true));
            w.push(wp([x0, p[1], z], yaw, true));
            for k in 1..=5 {
                w.push(loose(wp([x0 + dir * 0.027 * f64::from(k), p[1], z], yaw, true), 0.02));
            }
            w.push(wp([x0 + dir * 0.135, p[1], 0.12], yaw, true));
        }
        Family::SlideOpen => {
            let hy = f.drawer[1] - FIXTURE_DEPTH / 2.0 - HANDLE_STANDOFF - drawer_q;
            let (hx, yaw) = (f.drawer[0], std::f64::consts::FRAC_PI_2);
            w.push(wp([hx, hy, 0.16], yaw, false));
            w.push(wp([hx, hy, 0.064], yaw, false));
            w.push(held(wp([hx, hy, 0.064], yaw, true), 2));
            w.push(loose(wp([hx, hy - 0.06, 0.064], yaw, true), 0.02));
            w.push(loose(wp([hx, hy - 0.115, 0.064], yaw, true), 0.02));
            w.push(held(wp([hx, hy - 0.115, 0.064], yaw, false), 1));
            w.push(wp([hx, hy - 0.14, 0.16], yaw, false));
        }
        Family::SlideClose => {
            let panel = f.drawer[1] - FIXTURE_DEPTH / 2.0 - drawer_q;
            let px = f.drawer[0] + 0.065;
            w.push(wp([px, panel - 0.05, 0.16], 0.0, true));
            w.push(wp([px, panel - 0.05, 0.06], 0.0, true));
            let end = f.drawer[1] - FIXTURE_DEPTH / 2.0 - 0.012 + 0.006;
            w.push(loose(wp([px, (panel + end) / 2.0, 0.06], 0.0, true), 0.02));
            w.push(loose(wp([px, end, 0.06], 0.0, true), 0.02));
            w.push(wp([px, end - 0.06, 0.16], 0.0, true));
        }
        Family::HingeOpen => {
            let hinge = [f.cabinet[0] - DOOR_WIDTH / 2.0, f.cabinet[1] - FIXTURE_DEPTH / 2.0];
            let handle = [DOOR_WIDTH - 0.03, -0.012 - HANDLE_STANDOFF];
            let at = |t: f64| door_point(hinge, t, handle);
            let h0 = at(door_q);
            w.push(wp([h0[0], h0[1], 0.2], -door_q, false));
            w.push(wp([h0[0], h0[1], 0.1], -door_q, false));
            w.push(held(wp([h0[0], h0[1], 0.1], -door_q, true), 2));
            let mut t = door_q;
            while t < 1.25 {
                t = (t + 0.2).min(1.25);
                let h = at(t);
                w.push(loose(wp([h[0], h[1], 0.1], -t, true), 0.02));
            }
            let h = at(t);
            w.push(held(wp([h[0], h[1], 0.1], -t, false), 1));
            let out = door_point(hinge, t, [handle[0], handle[1] - 0.06]);
            w.push(wp([out[0], out[1], 0.2], -t, false));
        }
        Family::HingeClose => {
            let hinge = [f.cabinet[0] - DOOR_WIDTH / 2.0, f.cabinet[1] - FIXTURE_DEPTH / 2.0];
            let at = |t: f64, off: f64| door_point(hinge, t, [0.085, -0.012 - off]);
            let a = at(door_q, 0.05);
            w.push(wp([a[0], a[1], 0.2], -door_q, true));
            w.push(wp([a[0], a[1], 0.09], -door_q, true));
            let mut t = door_q;
            loop {
                let p = at(t, 0.006);
                w.push(loose(wp([p[0], p[1], 0.09], -t.max(0.0), true), 0.025));
                if t <= -0.05 {
                    break;
                }
                t -= 0.25;
                t = t.max(-0.05);
            }
            let p = at(-0.05, 0.08);
            w.push(wp([p[0], p[1], 0.2], 0.0, true));
        }
        Family::Trace => {
            // Come down onto the first point from above, then pass through the rest, the
            // grip closed (as for a push or a press) and the yaw at rest.
            let Some(first) = spec.path.first() else { return w };
            w.push(wp([first[0], first[1], first[2] + 0.06], 0.0, true));
            for p in &spec.path {
                w.push(loose(wp(*p, 0.0, true), 0.015));
            }
        }
        Family::Press => {
            let [bx, by] = f.button;
            w.push(wp([bx, by, 0.15], 0.0, true));
            w.push(wp([bx, by, 0.09], 0.0, true));
            w.push(held(loose(wp([bx, by, 0.058], 0.0, true), 0.02), 1));
            w.push(wp([bx, by, 0.15], 0.0, true));
        }
    }
    w
}

/// Where the task's motion starts: the second waypoint of [`plan_of`], the point every plan
/// comes down to from above before its first contact (at the grasp for picks and wipes,
/// behind the object for a push, at the handle for a pull, in front of the panel or door
/// to close it, just above the button). The simulated human hand goes there too, so how
/// close a rollout's gripper comes to it says whether the robot went where the video went,
/// success or not. None when the plan is empty (the task's object is missing).
pub fn start_point_of(
    spec: &SceneSpec,
    fixtures: (f64, f64, f64),
    target_pose: Option<([f64; 3], [f64; 4])>,
) -> Option<[f64; 3]> {
    plan_of(spec, fixtures, target_pose).get(1).map(|w| w.pos)
}
