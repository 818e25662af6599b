//! Images cut into patches on plain `f32` slices: `[B, C, H, W]` to `[B, (H/p)(W/p), C p p]`,
//! each patch's rows copied whole, and back for the gradient. burn's reshape, permute and
//! copy of the same took 5.5% of a `tiny` training step (docs/training_speed.md).

use rayon::prelude::*;

/// The sizes of one call: images `[batch, channels, height, width]`, square patches of `patch`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Images.
    pub batch: usize,
    /// Channels an image.
    pub channels: usize,
    /// Rows of pixels.
    pub height: usize,
    /// Columns of pixels.
    pub width: usize,
    /// A patch's side.
    pub patch: usize,
}

impl Dims {
    fn image(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Calls `f(pixel offset, patch offset)` for every run of `patch` pixels of one image: its
    /// offset in the image `[C, H, W]` and in the patches `[P, C p p]`.
    #[inline(always)]
    fn runs(&self, mut f: impl FnMut(usize, usize)) {
        let (p, c, h, w) = (self.patch, self.channels, self.height, self.width);
        let (gh, gw) = (h / p, w / p);
        for gy in 0..gh {
            for gx in 0..gw {
                let at = (gy * gw + gx) * c * p * p;
                for ch in 0..c {
                    for py in 0..p {
                        f(ch * h * w + (gy * p + py) * w + gx * p, at + (ch * p + py) * p);
                    }
                }
            }
        }
    }
}

/// The patches of every image of `x`.
pub fn forward(x: &[f32], d: Dims) -> Vec<f32> {
    assert!(
        d.patch > 0 && d.height.is_multiple_of(d.patch) && d.width.is_multiple_of(d.patch),
        "patches of {} do not tile {d:?}",
        d.patch
    );
    let mut out = vec![0.0f32; x.len()];
    out.par_chunks_mut(d.image()).zip(x.par_chunks(d.image())).for_each(|(out, x)| {
        d.runs(|src, dst| out[dst..dst + d.patch].copy_from_slice(&x[src..src + d.patch]));
    });
    out
}

/// The images whose patches are `patches` (the gradient of [`forward`]: each pixel is in one
/// patch).
pub fn backward(patches: &[f32], d: Dims) -> Vec<f32> {
    let mut out = vec![0.0f32; patches.len()];
    out.par_chunks_mut(d.image()).zip(patches.par_chunks(d.image())).for_each(|(out, x)| {
        d.runs(|src, dst| out[src..src + d.patch].copy_from_slice(&x[dst..dst + d.patch]));
    });
    out
}
