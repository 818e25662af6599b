//! Headless rendering with MuJoCo's own renderer on an EGL context (Mesa's surfaceless
//! platform on CPU machines, the GPU's EGL where there is one).
//!
//! A [`Renderer`] owns one GL context, current on the thread that made it, so it is not
//! `Send`: make one per thread. It serves every scene of the tabletop family without
//! re-creating its GL resources, because all scenes share one structure; only the table
//! texture is uploaded again when a new scene is prepared.

#![allow(unsafe_code)]

use std::marker::PhantomData;
use std::mem::ManuallyDrop;

use khronos_egl as egl;
use mujoco_rs::mujoco_c::{mjtCatBit, mjtObj, mjtRndFlag};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use crate::error::SimError;

const EGL_PLATFORM_SURFACELESS_MESA: egl::Enum = 0x31DD;

/// Held by a renderer for each of its GL calls, so that the renderers of a process (one a
/// thread) take turns in the driver. Mesa 22.3's software driver (Debian 12's `swrast_dri`)
/// crashes now and then, in the same driver function, when two threads' contexts draw or
/// upload textures at once: 5 of 15 runs of `g2a datagen --episodes 128` on two threads
/// died of a SIGSEGV inside `mjr_render` or `mjr_uploadTexture`.
static GL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Takes [`GL`]; a thread that panicked holding it left no GL state half made that another
/// context depends on, so a poisoned lock is taken as it is.
fn gl_turn() -> std::sync::MutexGuard<'static, ()> {
    GL.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Rendering quality switches. Both default to off: on a software rasterizer shadows and
/// multisampling cost 7-20x.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RenderQuality {
    /// Shadow mapping from the key light.
    pub shadows: bool,
    /// 4x multisample anti-aliasing.
    pub multisample: bool,
}

/// An RGB image, rows top to bottom.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes, row-major, top row first.
    pub rgb: Vec<u8>,
}

impl Frame {
    /// The RGB value at (column `u`, row `v`).
    pub fn pixel(&self, u: u32, v: u32) -> Option<[u8; 3]> {
        if u >= self.width || v >= self.height {
            return None;
        }
        let i = ((v * self.width + u) * 3) as usize;
        Some([self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]])
    }
}

/// Changes applied to one render only: what a generated video may need that the physical
/// scene does not have (a moving camera, an object whose look morphs).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ViewTweaks {
    /// Camera position and rotation (row-major; columns: image right, image up, backwards)
    /// instead of the model camera's.
    pub camera: Option<([f64; 3], [f64; 9])>,
    /// Geoms drawn with another colour and a size multiplier: (geom id, rgba, scale).
    pub geoms: Vec<(usize, [f32; 4], f32)>,
}

/// Depth in metres and per-pixel geom ids of one view, rows top to bottom.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthSeg {
    /// Distance along the camera axis, metres.
    pub depth_m: Vec<f32>,
    /// Model geom id per pixel, -1 for background or non-geom objects.
    pub geom: Vec<i32>,
}

struct EglContext {
    egl: egl::DynamicInstance<egl::EGL1_5>,
    display: egl::Display,
    context: egl::Context,
}

impl EglContext {
    fn new() -> Result<Self, SimError> {
        // `G2A_EGL_LIBRARY` picks another vendor's libEGL (a GPU driver's, say).
        let lib = std::env::var("G2A_EGL_LIBRARY").unwrap_or_else(|_| "libEGL.so.1".to_string());
        // SAFETY: loading libEGL runs its initialisers, which have no preconditions.
        let egl = unsafe { egl::DynamicInstance::<egl::EGL1_5>::load_required_from_filename(&lib) }
            .map_err(|e| SimError::Egl(format!("could not load {lib} ({e})")))?;
        // SAFETY: the surfaceless platform takes the default (null) native display.
        let display = unsafe {
            egl.get_platform_display(EGL_PLATFORM_SURFACELESS_MESA, egl::DEFAULT_DISPLAY, &[egl::ATTRIB_NONE])
        }
        .map_err(|e| SimError::Egl(format!("no surfaceless EGL display ({e})")))?;
        egl.initialize(display).map_err(|e| SimError::Egl(format!("eglInitialize failed ({e})")))?;
        let attrs = [
            egl::SURFACE_TYPE,
            egl::PBUFFER_BIT,
            egl::RENDERABLE_TYPE,
            egl::OPENGL_BIT,
            egl::RED_SIZE,
            8,
            egl::GREEN_SIZE,
            8,
            egl::BLUE_SIZE,
            8,
            egl::ALPHA_SIZE,
            8,
            egl::DEPTH_SIZE,
            24,
            egl::STENCIL_SIZE,
            8,
            egl::NONE,
        ];
        let config = egl
            .choose_first_config(display, &attrs)
            .map_err(|e| SimError::Egl(format!("eglChooseConfig failed ({e})")))?
            .ok_or_else(|| SimError::Egl("no EGL config with RGBA8, depth 24 and OpenGL".into()))?;
        egl.bind_api(egl::OPENGL_API).map_err(|e| SimError::Egl(format!("eglBindAPI(OpenGL) failed ({e})")))?;
        let context = egl
            .create_context(display, config, None, &[egl::NONE])
            .map_err(|e| SimError::Egl(format!("eglCreateContext failed ({e})")))?;
        egl.make_current(display, None, None, Some(context))
            .map_err(|e| SimError::Egl(format!("eglMakeCurrent without a surface failed ({e})")))?;
        Ok(EglContext { egl, display, context })
    }
}

impl Drop for EglContext {
    fn drop(&mut self) {
        // Errors on teardown leave nothing to recover; the process keeps running.
        let _ = self.egl.make_current(self.display, None, None, None);
        let _ = self.egl.destroy_context(self.display, self.context);
    }
}

/// An offscreen renderer for one camera of the tabletop scenes.
pub struct Renderer {
    // Dropped by hand, in this order, in [`GL`]'s turn: MuJoCo's GL objects go before the
    // context that owns them.
    ctx: ManuallyDrop<MjrContext>,
    scene: MjvScene,
    opt: MjvOption,
    pert: MjvPerturb,
    cam: MjvCamera,
    width: u32,
    height: u32,
    quality: RenderQuality,
    egl: ManuallyDrop<EglContext>,
    _not_send: PhantomData<*const ()>,
}

impl Drop for Renderer {
    fn drop(&mut self) {
        // MuJoCo frees its GL objects (by name) in whichever context is current; with two
        // renderers on one thread that would be the other one's, deleting its textures and
        // buffers. Make ours current first (and drop the fields even if that fails).
        let _turn = gl_turn();
        let _ = self.make_current();
        // SAFETY: neither field is used again: `self` is being dropped, and nothing else
        // drops them.
        unsafe {
            ManuallyDrop::drop(&mut self.ctx);
            ManuallyDrop::drop(&mut self.egl);
        }
    }
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer").field("width", &self.width).field("height", &self.height).finish_non_exhaustive()
    }
}

impl Renderer {
    /// Creates a GL context on this thread and MuJoCo's rendering resources for `model`,
    /// drawing `width` x `height` images from the camera named `camera`.
    pub fn new(
        model: &MjModel,
        camera: &str,
        width: u32,
        height: u32,
        quality: RenderQuality,
    ) -> Result<Self, SimError> {
        if width == 0 || height == 0 || width > 2048 || height > 2048 {
            return Err(SimError::Render(format!("image size {width}x{height} is outside 1..=2048 pixels")));
        }
        let _turn = gl_turn();
        let egl = EglContext::new()?;
        let ctx = make_context(model, width, height, quality);
        let cam_id = model
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, camera)
            .ok_or_else(|| SimError::MissingElement { kind: "camera", name: camera.to_string() })?;
        // Group 5 holds sites and helpers that must never show.
        let opt = MjvOption { sitegroup: [0; 6], ..Default::default() };
        let scene = MjvScene::new(model, 2000);
        Ok(Renderer {
            ctx: ManuallyDrop::new(ctx),
            scene,
            opt,
            pert: MjvPerturb::default(),
            cam: MjvCamera::new_fixed(cam_id),
            width,
            height,
            quality,
            egl: ManuallyDrop::new(egl),
            _not_send: PhantomData,
        })
    }

    /// Image width.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Its shadows and multisampling.
    pub fn quality(&self) -> RenderQuality {
        self.quality
    }

    /// The front-camera renderer in `slot`, prepared for `model`: the one there when it draws
    /// `width` x `height` images at `quality`, otherwise a new one in its place (a renderer
    /// left by an episode of another size or quality is replaced, not reused).
    pub fn front_in<'s>(
        slot: &'s mut Option<Renderer>,
        model: &MjModel,
        width: u32,
        height: u32,
        quality: RenderQuality,
    ) -> Result<&'s mut Renderer, SimError> {
        match slot {
            Some(r) if (r.width, r.height, r.quality) == (width, height, quality) => {
                r.prepare(model)?;
            }
            _ => *slot = Some(Renderer::new(model, "front", width, height, quality)?),
        }
        slot.as_mut().ok_or_else(|| SimError::Render("no renderer".into()))
    }

    /// Readies the renderer for a new scene: reuses the GL resources when the model has
    /// the same structure (re-uploading its textures), rebuilds them otherwise.
    pub fn prepare(&mut self, model: &MjModel) -> Result<(), SimError> {
        let _turn = self.turn()?;
        if self.ctx.is_compatible_with_model(model) && self.scene.is_compatible_with_model(model) {
            for t in 0..model.ntex() as usize {
                self.ctx.upload_texture(model, t).map_err(|e| SimError::Render(e.to_string()))?;
            }
        } else {
            *self.ctx = make_context(model, self.width, self.height, self.quality);
            self.scene = MjvScene::new(model, 2000);
        }
        Ok(())
    }

    /// Takes [`GL`]'s turn and makes this renderer's context current; the turn lasts as
    /// long as the guard.
    fn turn(&self) -> Result<std::sync::MutexGuard<'static, ()>, SimError> {
        let turn = gl_turn();
        self.make_current()?;
        Ok(turn)
    }

    fn make_current(&self) -> Result<(), SimError> {
        self.egl
            .egl
            .make_current(self.egl.display, None, None, Some(self.egl.context))
            .map_err(|e| SimError::Egl(format!("eglMakeCurrent failed ({e})")))
    }

    fn viewport(&self) -> MjrRectangle {
        MjrRectangle { left: 0, bottom: 0, width: self.width as i32, height: self.height as i32 }
    }

    fn draw<M: ModelType>(&mut self, data: &mut MjData<M>, segment: bool, tweaks: &ViewTweaks) {
        self.scene.update_with_catmask(data, &self.opt, &self.pert, &mut self.cam, mjtCatBit::mjCAT_ALL as i32);
        // SAFETY: the scene was just updated, so `geoms` holds `ngeom` initialised entries
        // and `camera` its two eyes; only their plain numeric fields are written.
        let scene = unsafe { self.scene.ffi_mut() };
        if !tweaks.geoms.is_empty() {
            let n = usize::try_from(scene.ngeom).unwrap_or(0);
            // SAFETY: as above.
            let geoms = unsafe { std::slice::from_raw_parts_mut(scene.geoms, n) };
            for g in geoms.iter_mut().filter(|g| g.objtype == mjtObj::mjOBJ_GEOM as i32) {
                if let Some((_, rgba, scale)) = tweaks.geoms.iter().find(|t| t.0 as i32 == g.objid) {
                    g.rgba = *rgba;
                    for k in 0..3 {
                        g.size[k] *= *scale;
                    }
                }
            }
        }
        if let Some((pos, m)) = tweaks.camera {
            for eye in scene.camera.iter_mut() {
                eye.pos = pos.map(|v| v as f32);
                eye.forward = [-m[2] as f32, -m[5] as f32, -m[8] as f32];
                eye.up = [m[1] as f32, m[4] as f32, m[7] as f32];
            }
        }
        let flags = &mut scene.flags;
        flags[mjtRndFlag::mjRND_SHADOW as usize] = u8::from(self.quality.shadows && !segment);
        flags[mjtRndFlag::mjRND_SEGMENT as usize] = u8::from(segment);
        flags[mjtRndFlag::mjRND_IDCOLOR as usize] = u8::from(segment);
        flags[mjtRndFlag::mjRND_SKYBOX as usize] = 0;
        let vp = self.viewport();
        self.scene.render(&vp, &self.ctx);
    }

    /// Renders the RGB image of the current state of `data`.
    pub fn render<M: ModelType>(&mut self, data: &mut MjData<M>) -> Result<Frame, SimError> {
        self.render_view(data, &ViewTweaks::default())
    }

    /// Renders the RGB image with per-render tweaks.
    pub fn render_view<M: ModelType>(&mut self, data: &mut MjData<M>, tweaks: &ViewTweaks) -> Result<Frame, SimError> {
        let turn = self.check(data.model())?;
        self.draw(data, false, tweaks);
        let mut rgb = vec![0u8; (self.width * self.height * 3) as usize];
        let vp = self.viewport();
        self.ctx.read_pixels(Some(&mut rgb), None, &vp).map_err(|e| SimError::Render(e.to_string()))?;
        drop(turn);
        flip_rows(&mut rgb, self.width as usize * 3);
        Ok(Frame { width: self.width, height: self.height, rgb })
    }

    /// Renders depth (metres along the camera axis) and per-pixel geom ids.
    pub fn render_depth_seg<M: ModelType>(&mut self, data: &mut MjData<M>) -> Result<DepthSeg, SimError> {
        self.render_depth_seg_view(data, &ViewTweaks::default())
    }

    /// Renders depth and geom ids with per-render tweaks.
    pub fn render_depth_seg_view<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        tweaks: &ViewTweaks,
    ) -> Result<DepthSeg, SimError> {
        let turn = self.check(data.model())?;
        let n = (self.width * self.height) as usize;
        let vp = self.viewport();
        self.draw(data, false, tweaks);
        let mut depth = vec![0f32; n];
        self.ctx.read_pixels(None, Some(&mut depth), &vp).map_err(|e| SimError::Render(e.to_string()))?;
        self.draw(data, true, tweaks);
        let mut seg_rgb = vec![0u8; n * 3];
        self.ctx.read_pixels(Some(&mut seg_rgb), None, &vp).map_err(|e| SimError::Render(e.to_string()))?;
        // The rest is arithmetic on this renderer's own buffers and scene: another renderer
        // may use the driver meanwhile.
        drop(turn);

        flip_rows(&mut depth, self.width as usize);
        let model = data.model();
        let extent = model.stat().extent;
        let near = (f64::from(model.vis().map.znear) * extent) as f32;
        let far = (f64::from(model.vis().map.zfar) * extent) as f32;
        for d in depth.iter_mut() {
            *d = near / (1.0 - *d * (1.0 - near / far));
        }
        flip_rows(&mut seg_rgb, self.width as usize * 3);
        let ffi = self.scene.ffi();
        let ngeom = usize::try_from(ffi.ngeom).unwrap_or(0);
        // SAFETY: `geoms` holds `ngeom` initialised entries after an update.
        let geoms = unsafe { std::slice::from_raw_parts(ffi.geoms, ngeom) };
        let mut by_segid = vec![-1i32; ngeom + 1];
        for g in geoms {
            if let Ok(s) = usize::try_from(g.segid)
                && s < by_segid.len()
                && g.objtype == mjtObj::mjOBJ_GEOM as i32
            {
                by_segid[s] = g.objid;
            }
        }
        let geom = seg_rgb
            .chunks_exact(3)
            .map(|p| {
                let id = i64::from(p[0]) + (i64::from(p[1]) << 8) + (i64::from(p[2]) << 16) - 1;
                usize::try_from(id).ok().and_then(|i| by_segid.get(i).copied()).unwrap_or(-1)
            })
            .collect();
        Ok(DepthSeg { depth_m: depth, geom })
    }

    /// [`Renderer::turn`] for a render of `model`, checking that its resources fit it.
    fn check(&self, model: &MjModel) -> Result<std::sync::MutexGuard<'static, ()>, SimError> {
        let turn = self.turn()?;
        if self.ctx.is_compatible_with_model(model) {
            Ok(turn)
        } else {
            Err(SimError::Render("the model changed structure; call Renderer::prepare first".into()))
        }
    }
}

fn make_context(model: &MjModel, width: u32, height: u32, quality: RenderQuality) -> MjrContext {
    let mut m = model.clone();
    let vis = m.vis_mut();
    vis.quality.offsamples = if quality.multisample { 4 } else { 0 };
    vis.global.offwidth = width as i32;
    vis.global.offheight = height as i32;
    if !quality.shadows {
        // A zero-sized shadow map is not allocated at all.
        vis.quality.shadowsize = 0;
    }
    // SAFETY: the caller made this thread's EGL context current, and it stays current on
    // this thread while the context lives (the renderer is not Send).
    let mut ctx = unsafe { MjrContext::new(&m) };
    ctx.offscreen();
    ctx
}

fn flip_rows<T: Copy>(buf: &mut [T], row: usize) {
    let rows = buf.len() / row;
    for r in 0..rows / 2 {
        let (top, bottom) = buf.split_at_mut((rows - 1 - r) * row);
        top[r * row..(r + 1) * row].swap_with_slice(&mut bottom[..row]);
    }
}

#[cfg(test)]
mod tests {
    use super::flip_rows;

    #[test]
    fn flip_rows_reverses_row_order() {
        let mut b = vec![1, 2, 3, 4, 5, 6];
        flip_rows(&mut b, 2);
        assert_eq!(b, vec![5, 6, 3, 4, 1, 2]);
    }
}
