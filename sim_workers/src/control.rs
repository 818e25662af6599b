//! Differential inverse kinematics: damped least squares on the end-effector site's
//! Jacobian, for a position target and a gripper pointing straight down with a given yaw.

// Index loops read like the formulas of small dense linear algebra.
#![allow(clippy::needless_range_loop)]

/// Weight of the orientation error against the position error (metres vs radians).
const ROT_WEIGHT: f64 = 0.35;
/// Damping of the least-squares solve.
const LAMBDA: f64 = 0.04;

/// The desired tool frame: x along `yaw` in the table plane, z pointing down.
pub fn desired_axes(yaw: f64) -> [[f64; 3]; 3] {
    let (s, c) = yaw.sin_cos();
    [[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]
}

/// Yaw of a tool frame given as a row-major rotation matrix (columns are the axes).
pub fn yaw_of(xmat: &[f64; 9]) -> f64 {
    xmat[3].atan2(xmat[0])
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// The 6-vector of position and weighted orientation error.
pub fn pose_error(pos: &[f64; 3], xmat: &[f64; 9], target: &[f64; 3], yaw: f64) -> [f64; 6] {
    let want = desired_axes(yaw);
    let mut rot = [0.0; 3];
    for (j, w) in want.iter().enumerate() {
        let have = [xmat[j], xmat[3 + j], xmat[6 + j]];
        let c = cross(have, *w);
        for k in 0..3 {
            rot[k] += 0.5 * c[k];
        }
    }
    [
        target[0] - pos[0],
        target[1] - pos[1],
        target[2] - pos[2],
        ROT_WEIGHT * rot[0],
        ROT_WEIGHT * rot[1],
        ROT_WEIGHT * rot[2],
    ]
}

/// Joint update `dq = (J^T J + lambda^2 I)^-1 J^T e` over the arm's `N` joints, where `jacp`
/// and `jacr` are MuJoCo's row-major 3 x nv Jacobians and `dofs` the arm's dof columns.
pub fn dls_step<const N: usize>(jacp: &[f64], jacr: &[f64], nv: usize, dofs: &[usize; N], err: &[f64; 6]) -> [f64; N] {
    let mut j = [[0.0f64; N]; 6];
    for (c, &dof) in dofs.iter().enumerate() {
        for r in 0..3 {
            j[r][c] = jacp[r * nv + dof];
            j[3 + r][c] = ROT_WEIGHT * jacr[r * nv + dof];
        }
    }
    let mut a = [[0.0f64; N]; N];
    let mut b = [0.0f64; N];
    for p in 0..N {
        for q in 0..N {
            a[p][q] = (0..6).map(|r| j[r][p] * j[r][q]).sum::<f64>();
        }
        a[p][p] += LAMBDA * LAMBDA;
        b[p] = (0..6).map(|r| j[r][p] * err[r]).sum();
    }
    solve(a, b)
}

/// Solves `a x = b` for a symmetric positive definite `a` (Cholesky).
fn solve<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> [f64; N] {
    for k in 0..N {
        let mut d = a[k][k];
        for p in 0..k {
            d -= a[k][p] * a[k][p];
        }
        let d = d.max(1e-12).sqrt();
        a[k][k] = d;
        for i in k + 1..N {
            let mut s = a[i][k];
            for p in 0..k {
                s -= a[i][p] * a[k][p];
            }
            a[i][k] = s / d;
        }
    }
    for i in 0..N {
        let mut s = b[i];
        for p in 0..i {
            s -= a[i][p] * b[p];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..N).rev() {
        let mut s = b[i];
        for p in i + 1..N {
            s -= a[p][i] * b[p];
        }
        b[i] = s / a[i][i];
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_a_known_system() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]];
        let x = [1.0, -2.0, 0.5];
        let b = [4.0 - 2.0, 1.0 - 6.0 + 0.5, -2.0 + 1.0];
        let got = solve(a, b);
        for k in 0..3 {
            assert!((got[k] - x[k]).abs() < 1e-12, "{got:?}");
        }
    }

    #[test]
    fn desired_frame_has_zero_error_and_yaw_reads_back() {
        for yaw in [-1.2, 0.0, 0.7] {
            let a = desired_axes(yaw);
            let xmat = [a[0][0], a[1][0], a[2][0], a[0][1], a[1][1], a[2][1], a[0][2], a[1][2], a[2][2]];
            let e = pose_error(&[0.0; 3], &xmat, &[0.0; 3], yaw);
            assert!(e.iter().all(|v| v.abs() < 1e-12), "{e:?}");
            assert!((yaw_of(&xmat) - yaw).abs() < 1e-12);
        }
    }
}
