//! Image augmentation: a translation, a brightness factor and colour jitter (contrast,
//! saturation, a colour cast), drawn per image stream from the sample's random stream.

use super::{Image, Rng};
use crate::config::TrainConfig;

/// How one image stream is augmented: a translation, a brightness factor, and the colour
/// jitter of [`Photometric`] (drawn only where it is on, so that a configuration without it
/// draws what it always drew).
#[derive(Debug, Clone, Copy)]
pub(super) struct Aug {
    pub(super) dx: i64,
    pub(super) dy: i64,
    pub(super) gain: f32,
    /// Per-channel gains (a colour cast), multiplying `gain`.
    pub(super) channel: [f32; 3],
    /// Contrast factor about each frame's mean luminance.
    pub(super) contrast: f32,
    /// Saturation factor about each pixel's luminance.
    pub(super) saturation: f32,
}

/// The colour-jitter shares of a training configuration (each 0 when off).
#[derive(Debug, Clone, Copy)]
pub(super) struct Photometric {
    pub(super) brightness: f64,
    pub(super) contrast: f64,
    pub(super) saturation: f64,
    pub(super) color: f64,
}

impl Photometric {
    pub(super) fn of(t: &TrainConfig) -> Self {
        Photometric { brightness: t.brightness, contrast: t.contrast, saturation: t.saturation, color: t.color }
    }
}

/// Rec. 601 luma weights.
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];

impl Aug {
    pub(super) fn draw(rng: &mut Rng, shift: usize, p: Photometric) -> Self {
        let s = shift as i64;
        let pick = |rng: &mut Rng| if s == 0 { 0 } else { rng.index((2 * s + 1) as usize) as i64 - s };
        let dx = pick(rng);
        let dy = pick(rng);
        let factor = |rng: &mut Rng, share: f64| (1.0 + share * (2.0 * rng.unit() - 1.0)) as f32;
        let gain = factor(rng, p.brightness);
        let mut aug = Aug { dx, dy, gain, ..Aug::NONE };
        if p.color > 0.0 {
            aug.channel = [factor(rng, p.color), factor(rng, p.color), factor(rng, p.color)];
        }
        if p.contrast > 0.0 {
            aug.contrast = factor(rng, p.contrast);
        }
        if p.saturation > 0.0 {
            aug.saturation = factor(rng, p.saturation);
        }
        aug
    }

    pub(super) const NONE: Aug = Aug { dx: 0, dy: 0, gain: 1.0, channel: [1.0; 3], contrast: 1.0, saturation: 1.0 };

    /// Writes `img` translated by (dx, dy) (edges repeat), its colours jittered, into `out` as
    /// CHW floats in [-0.5, 0.5].
    pub(super) fn write(&self, img: &Image, out: &mut Vec<f32>) {
        let (w, h) = (img.width as i64, img.height as i64);
        let plane = (w * h) as usize;
        let gains = self.channel.map(|c| self.gain * c);
        let base = out.len();
        out.resize(base + 3 * plane, 0.0);
        // Contrast pivots on the frame's mean luminance after its gains (before translation).
        let mean = if self.contrast == 1.0 {
            0.0
        } else {
            let sum: f32 = img
                .rgb
                .chunks_exact(3)
                .map(|px| (0..3).map(|c| LUMA[c] * f32::from(px[c]) / 255.0 * gains[c]).sum::<f32>())
                .sum();
            sum / plane as f32
        };
        // Each channel's byte values scaled by its gain, and each column's source column:
        // computed once a frame instead of once a pixel (the same floats either way).
        let scaled: [[f32; 256]; 3] = std::array::from_fn(|c| std::array::from_fn(|b| b as f32 / 255.0 * gains[c]));
        let source = |i: i64, shift: i64, n: i64| (i - shift).clamp(0, n - 1) as usize;
        let columns: Vec<usize> = (0..w).map(|x| source(x, self.dx, w)).collect();
        let (contrast, saturation) = (self.contrast != 1.0, self.saturation != 1.0);
        let (r, rest) = out[base..].split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        let row = w as usize;
        for (y, ((r, g), b)) in
            r.chunks_exact_mut(row).zip(g.chunks_exact_mut(row)).zip(b.chunks_exact_mut(row)).enumerate()
        {
            let src = &img.rgb[source(y as i64, self.dy, h) * row * 3..][..row * 3];
            for (((r, g), b), &sx) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()).zip(&columns) {
                let px = &src[sx * 3..][..3];
                let mut v = [scaled[0][px[0] as usize], scaled[1][px[1] as usize], scaled[2][px[2] as usize]];
                if contrast {
                    v = v.map(|u| (u - mean) * self.contrast + mean);
                }
                if saturation {
                    let gray: f32 = (0..3).map(|c| LUMA[c] * v[c]).sum();
                    v = v.map(|u| gray + (u - gray) * self.saturation);
                }
                *r = v[0].clamp(0.0, 1.0) - 0.5;
                *g = v[1].clamp(0.0, 1.0) - 0.5;
                *b = v[2].clamp(0.0, 1.0) - 0.5;
            }
        }
    }

    pub(super) fn point(&self, p: [f32; 2], size: usize) -> [f32; 2] {
        [p[0] + self.dx as f32 / size as f32, p[1] + self.dy as f32 / size as f32]
    }
}
