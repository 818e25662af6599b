//! Images a person can look at: PNG stills, side-by-side strips and animated PNGs.

use std::io::Write;
use std::path::Path;

use crate::error::SimError;
use crate::render::Frame;

fn io_err(what: &str, path: &Path) -> impl FnOnce(std::io::Error) -> SimError {
    let (what, path) = (what.to_string(), path.to_path_buf());
    move |cause| SimError::Io { what, path, cause }
}

fn enc_err(path: &Path) -> impl Fn(png::EncodingError) -> SimError {
    let path = path.to_path_buf();
    move |e| SimError::Io { what: "encoding PNG".into(), path: path.clone(), cause: std::io::Error::other(e) }
}

/// Encodes one frame as PNG bytes.
pub fn png_bytes(frame: &Frame) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, frame.width, frame.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        // Writing into a Vec cannot fail, and the frame's size matches its header.
        if let Ok(mut w) = enc.write_header() {
            let _ = w.write_image_data(&frame.rgb);
        }
    }
    out
}

/// The most pixels a decoded frame may have (4096 x 4096): a PNG's header names its size,
/// and a forged one must not make the decoder allocate terabytes.
pub const MAX_PNG_PIXELS: u64 = 1 << 24;

/// Decodes PNG bytes into an RGB frame.
pub fn decode_png(bytes: &[u8]) -> Result<Frame, String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| e.to_string())?;
    let (w, h) = (reader.info().width, reader.info().height);
    if u64::from(w) * u64::from(h) > MAX_PNG_PIXELS {
        return Err(format!("a PNG of {w}x{h} is over the {MAX_PNG_PIXELS} pixels a frame may have"));
    }
    let size = reader.output_buffer_size().ok_or("PNG too large")?;
    let mut buf = vec![0; size];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        other => return Err(format!("unsupported PNG colour type {other:?}")),
    };
    Ok(Frame { width: info.width, height: info.height, rgb })
}

/// Places frames of equal height side by side.
pub fn hstack(frames: &[&Frame]) -> Frame {
    let height = frames.iter().map(|f| f.height).max().unwrap_or(0);
    let width: u32 = frames.iter().map(|f| f.width).sum();
    let mut rgb = vec![0u8; (width * height * 3) as usize];
    let mut x0 = 0;
    for f in frames {
        for v in 0..f.height {
            let src = &f.rgb[(v * f.width * 3) as usize..((v + 1) * f.width * 3) as usize];
            let dst = ((v * width + x0) * 3) as usize;
            rgb[dst..dst + src.len()].copy_from_slice(src);
        }
        x0 += f.width;
    }
    Frame { width, height, rgb }
}

/// Tiles frames of one size into a grid with `cols` columns (a contact sheet).
pub fn grid(frames: &[&Frame], cols: usize) -> Frame {
    let cols = cols.max(1);
    let rows: Vec<Frame> = frames.chunks(cols).map(hstack).collect();
    let width = rows.iter().map(|r| r.width).max().unwrap_or(0);
    let height: u32 = rows.iter().map(|r| r.height).sum();
    let mut rgb = vec![0u8; (width * height * 3) as usize];
    let mut y0 = 0;
    for r in &rows {
        for v in 0..r.height {
            let src = &r.rgb[(v * r.width * 3) as usize..((v + 1) * r.width * 3) as usize];
            let dst = (((y0 + v) * width) * 3) as usize;
            rgb[dst..dst + src.len()].copy_from_slice(src);
        }
        y0 += r.height;
    }
    Frame { width, height, rgb }
}

/// Writes an atomic file: a temporary sibling first, renamed into place when complete. A
/// write that fails (a full disk, say) leaves neither: the temporary file is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    let tmp = partial_path(path);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(io_err("creating", &tmp))?;
        f.write_all(bytes).map_err(io_err("writing", &tmp))?;
        f.sync_all().map_err(io_err("syncing", &tmp))?;
        std::fs::rename(&tmp, path).map_err(io_err("renaming into place", path))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// The temporary name a file is written under before it is complete.
pub fn partial_path(path: &Path) -> std::path::PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".partial");
    path.with_file_name(name)
}

/// Writes one frame as a PNG file.
pub fn write_png(path: &Path, frame: &Frame) -> Result<(), SimError> {
    write_atomic(path, &png_bytes(frame))
}

/// Writes frames as an animated PNG at `fps`.
pub fn write_apng(path: &Path, frames: &[Frame], fps: u16) -> Result<(), SimError> {
    let Some(first) = frames.first() else {
        return Err(SimError::Render(format!("no frames to animate into {}", path.display())));
    };
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, first.width, first.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        enc.set_animated(frames.len() as u32, 0).map_err(enc_err(path))?;
        enc.set_frame_delay(1, fps.max(1)).map_err(enc_err(path))?;
        let mut w = enc.write_header().map_err(enc_err(path))?;
        for f in frames {
            if f.width != first.width || f.height != first.height {
                return Err(SimError::Render(format!(
                    "frames of different sizes cannot be animated into {}",
                    path.display()
                )));
            }
            w.write_image_data(&f.rgb).map_err(enc_err(path))?;
        }
        w.finish().map_err(enc_err(path))?;
    }
    write_atomic(path, &out)
}
