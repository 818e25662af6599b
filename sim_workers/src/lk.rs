//! Pyramidal Lucas-Kanade point tracking with a forward-backward check, for any video
//! (a real video model's included). Points are tracked frame to frame in parallel (rayon),
//! from each query's frame forwards and backwards; a point whose backward track misses its
//! start by more than `fb_max_px`, or whose window has too little texture, is lost and stays
//! invisible from there on (in that direction).

use rayon::prelude::*;

use crate::render::Frame;
use crate::tracks::{Query, TrackError, Tracker, Tracks, check_input};

/// Pyramidal Lucas-Kanade settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LucasKanade {
    /// Pyramid levels (1 = no pyramid).
    pub levels: usize,
    /// Half size of the square window, pixels.
    pub radius: i32,
    /// Gauss-Newton iterations per level.
    pub iterations: usize,
    /// Forward-backward error above which a point is lost, pixels.
    pub fb_max_px: f32,
    /// Smallest eigenvalue of the window's structure tensor (per pixel) to trust it.
    pub min_eigen: f32,
}

/// Default texture threshold: below it a window is too flat to localise.
pub const MIN_EIGEN: f32 = 2e-5;

impl Default for LucasKanade {
    fn default() -> Self {
        LucasKanade { levels: 3, radius: 6, iterations: 20, fb_max_px: 1.0, min_eigen: MIN_EIGEN }
    }
}

#[derive(Debug, Clone)]
struct Gray {
    w: usize,
    h: usize,
    px: Vec<f32>,
}

impl Gray {
    fn from_frame(f: &Frame) -> Self {
        let px = f
            .rgb
            .chunks_exact(3)
            .map(|p| (0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])) / 255.0)
            .collect();
        Gray { w: f.width as usize, h: f.height as usize, px }
    }

    fn get(&self, x: i64, y: i64) -> f32 {
        let x = x.clamp(0, self.w as i64 - 1) as usize;
        let y = y.clamp(0, self.h as i64 - 1) as usize;
        self.px[y * self.w + x]
    }

    /// Bilinear sample with clamped borders.
    fn sample(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as i64, y0 as i64);
        let a = self.get(xi, yi);
        let b = self.get(xi + 1, yi);
        let c = self.get(xi, yi + 1);
        let d = self.get(xi + 1, yi + 1);
        a + (b - a) * fx + (c - a) * fy + (a - b - c + d) * fx * fy
    }

    /// Blurs (1 4 6 4 1) and halves.
    fn down(&self) -> Gray {
        let k = [1.0, 4.0, 6.0, 4.0, 1.0];
        let (w2, h2) = (self.w.div_ceil(2), self.h.div_ceil(2));
        let mut px = vec![0.0; w2 * h2];
        for y in 0..h2 {
            for x in 0..w2 {
                let mut s = 0.0;
                for (j, kj) in k.iter().enumerate() {
                    for (i, ki) in k.iter().enumerate() {
                        s += kj * ki * self.get(2 * x as i64 + i as i64 - 2, 2 * y as i64 + j as i64 - 2);
                    }
                }
                px[y * w2 + x] = s / 256.0;
            }
        }
        Gray { w: w2, h: h2, px }
    }
}

fn pyramid(f: &Frame, levels: usize) -> Vec<Gray> {
    let mut p = vec![Gray::from_frame(f)];
    for _ in 1..levels.max(1) {
        let next = p[p.len() - 1].down();
        if next.w < 8 || next.h < 8 {
            break;
        }
        p.push(next);
    }
    p
}

impl LucasKanade {
    /// Tracks one point from `a` to `b` (pyramids); `None` when the window is flat or the
    /// solve diverges.
    fn flow(&self, a: &[Gray], b: &[Gray], p: [f32; 2]) -> Option<[f32; 2]> {
        let levels = a.len().min(b.len());
        let mut g = [0.0f32; 2];
        for l in (0..levels).rev() {
            let s = (1u32 << l) as f32;
            let (ia, ib) = (&a[l], &b[l]);
            let c = [p[0] / s, p[1] / s];
            let r = self.radius;
            let mut gxx = 0.0;
            let mut gxy = 0.0;
            let mut gyy = 0.0;
            let mut win = Vec::with_capacity(((2 * r + 1) * (2 * r + 1)) as usize);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (x, y) = (c[0] + dx as f32, c[1] + dy as f32);
                    let ix = (ia.sample(x + 1.0, y) - ia.sample(x - 1.0, y)) / 2.0;
                    let iy = (ia.sample(x, y + 1.0) - ia.sample(x, y - 1.0)) / 2.0;
                    gxx += ix * ix;
                    gxy += ix * iy;
                    gyy += iy * iy;
                    win.push((x, y, ia.sample(x, y), ix, iy));
                }
            }
            let n = win.len() as f32;
            let det = gxx * gyy - gxy * gxy;
            let tr = gxx + gyy;
            let min_eig = (tr - ((gxx - gyy).powi(2) + 4.0 * gxy * gxy).sqrt()) / 2.0;
            if det.abs() < 1e-12 || min_eig / n < self.min_eigen {
                return None;
            }
            let mut v = [0.0f32; 2];
            for _ in 0..self.iterations {
                let mut bx = 0.0;
                let mut by = 0.0;
                for &(x, y, i0, ix, iy) in &win {
                    let diff = i0 - ib.sample(x + g[0] + v[0], y + g[1] + v[1]);
                    bx += diff * ix;
                    by += diff * iy;
                }
                let nu = [(gyy * bx - gxy * by) / det, (gxx * by - gxy * bx) / det];
                v[0] += nu[0];
                v[1] += nu[1];
                if !(v[0].is_finite() && v[1].is_finite()) || v[0].abs() > 64.0 || v[1].abs() > 64.0 {
                    return None;
                }
                if nu[0].abs() + nu[1].abs() < 0.01 {
                    break;
                }
            }
            g = if l > 0 { [2.0 * (g[0] + v[0]), 2.0 * (g[1] + v[1])] } else { [g[0] + v[0], g[1] + v[1]] };
        }
        Some([p[0] + g[0], p[1] + g[1]])
    }
}

impl LucasKanade {
    /// One step of a point from frame `a` to frame `b`: where it goes, and whether it is
    /// still trusted (the backward track returns to it, and it stays in the image).
    fn step(&self, a: &[Gray], b: &[Gray], (p, alive): ([f32; 2], bool), w: u32, h: u32) -> ([f32; 2], bool) {
        if !alive {
            return (p, false);
        }
        let Some(fwd) = self.flow(a, b, p) else { return (p, false) };
        let Some(back) = self.flow(b, a, fwd) else { return (fwd, false) };
        let fb = (back[0] - p[0]).hypot(back[1] - p[1]);
        let inside = fwd[0] >= 0.0 && fwd[1] >= 0.0 && fwd[0] <= (w - 1) as f32 && fwd[1] <= (h - 1) as f32;
        (fwd, fb <= self.fb_max_px && inside)
    }
}

impl Tracker for LucasKanade {
    fn track(&self, frames: &[Frame], queries: &[Query]) -> Result<Tracks, TrackError> {
        let (w, h) = check_input(frames, queries)?;
        let pyramids: Vec<Vec<Gray>> = frames.par_iter().map(|f| pyramid(f, self.levels)).collect();
        let (t_len, n) = (frames.len(), queries.len());
        // Each query from its own frame: forwards to the last frame, backwards to the first.
        let columns: Vec<Vec<([f32; 2], bool)>> = queries
            .par_iter()
            .map(|q| {
                let s = q.t as usize;
                let mut col = vec![(q.xy, false); t_len];
                col[s] = (q.xy, true);
                for t in s + 1..t_len {
                    col[t] = self.step(&pyramids[t - 1], &pyramids[t], col[t - 1], w, h);
                }
                for t in (0..s).rev() {
                    col[t] = self.step(&pyramids[t + 1], &pyramids[t], col[t + 1], w, h);
                }
                col
            })
            .collect();
        let mut xy = Vec::with_capacity(t_len * n);
        let mut visible = Vec::with_capacity(t_len * n);
        for t in 0..t_len {
            for col in &columns {
                xy.push(col[t].0);
                visible.push(col[t].1);
            }
        }
        Ok(Tracks { frames: t_len, points: n, xy, visible })
    }
}
