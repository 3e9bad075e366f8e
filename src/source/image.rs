//! PNG input/output for masks (8-bit grey), depth (16-bit grey, millimetres)
//! and colour (8-bit RGB).

use std::path::Path;

use crate::geom::Rgb;

/// Pixel layout of a PNG.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PngKind {
    /// 8-bit grey.
    Grey8,
    /// 16-bit grey.
    Grey16,
    /// 8-bit RGB.
    Rgb8,
}

/// Encodes pixels as PNG bytes.
pub fn encode_png(width: u32, height: u32, kind: PngKind, bytes: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        let (c, d) = match kind {
            PngKind::Grey8 => (png::ColorType::Grayscale, png::BitDepth::Eight),
            PngKind::Grey16 => (png::ColorType::Grayscale, png::BitDepth::Sixteen),
            PngKind::Rgb8 => (png::ColorType::Rgb, png::BitDepth::Eight),
        };
        enc.set_color(c);
        enc.set_depth(d);
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(bytes).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// 16-bit depth in millimetres as PNG (big-endian samples, as PNG stores them).
pub fn encode_depth_png(width: u32, height: u32, mm: &[u16]) -> Result<Vec<u8>, String> {
    let be: Vec<u8> = mm.iter().flat_map(|d| d.to_be_bytes()).collect();
    encode_png(width, height, PngKind::Grey16, &be)
}

/// Colour as PNG.
pub fn encode_rgb_png(width: u32, height: u32, rgb: &[Rgb]) -> Result<Vec<u8>, String> {
    encode_png(width, height, PngKind::Rgb8, rgb.as_flattened())
}

/// A decoded PNG: size, layout and raw samples (16-bit samples big-endian).
pub struct DecodedPng {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Layout.
    pub kind: PngKind,
    /// Samples.
    pub bytes: Vec<u8>,
}

/// Reads a PNG (grey 8/16 or RGB 8); the error names the file.
pub fn read_png(path: &Path) -> Result<DecodedPng, String> {
    // a FIFO or device is refused before it can block or never end
    let (file, _) = crate::fsutil::open_regular(path, crate::fsutil::MAX_FILE_BYTES)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let dec = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = dec
        .read_info()
        .map_err(|e| format!("{}: PNG: {e}", path.display()))?;
    let mut buf = vec![0u8; reader.output_buffer_size().unwrap_or(0)];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("{}: PNG: {e}", path.display()))?;
    buf.truncate(info.buffer_size());
    let kind = match (info.color_type, info.bit_depth) {
        (png::ColorType::Grayscale, png::BitDepth::Eight) => PngKind::Grey8,
        (png::ColorType::Grayscale, png::BitDepth::Sixteen) => PngKind::Grey16,
        (png::ColorType::Rgb, png::BitDepth::Eight) => PngKind::Rgb8,
        (c, d) => {
            return Err(format!(
                "{}: PNG is {c:?} {d:?}, expected 8/16-bit grey or 8-bit RGB",
                path.display()
            ));
        }
    };
    Ok(DecodedPng {
        width: info.width,
        height: info.height,
        kind,
        bytes: buf,
    })
}
