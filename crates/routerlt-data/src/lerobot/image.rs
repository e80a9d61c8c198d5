//! PNG encoding/decoding of camera frames as stored in `image` features (`struct {bytes, path}`, as the HF
//! `datasets.Image` feature writes them).

use crate::error::{DataError, Result};
use std::io::Cursor;
use std::path::Path;

const PNG_MAGIC: &[u8] = b"\x89PNG\r\n\x1a\n";

/// Encode an HWC RGB8 buffer as PNG. `Fast` compression: demonstration writing is bound by PNG encoding, and the
/// fdeflate fast path keeps it several times faster than `Balanced` at a modest size cost.
pub fn encode_png(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>> {
    if rgb.len() != (width as usize) * (height as usize) * 3 {
        return Err(DataError::BadInput(format!(
            "image buffer has {} bytes, expected {width}x{height}x3 = {}",
            rgb.len(),
            width as usize * height as usize * 3
        )));
    }
    let mut out = Vec::with_capacity(rgb.len() / 2 + 64);
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| DataError::BadInput(format!("png header: {e}")))?;
    w.write_image_data(rgb).map_err(|e| DataError::BadInput(format!("png encode: {e}")))?;
    w.finish().map_err(|e| DataError::BadInput(format!("png finish: {e}")))?;
    Ok(out)
}

/// Decode PNG bytes to HWC RGB8, checking the size against the feature's `[height, width, 3]`.
/// `file`/`what` name where the bytes came from for the error message (e.g. the parquet file and
/// `"observation.images.image, row 17"`).
pub fn decode_png(bytes: &[u8], height: usize, width: usize, file: &Path, what: &str) -> Result<Vec<u8>> {
    if !bytes.starts_with(PNG_MAGIC) {
        let kind = if bytes.starts_with(&[0xFF, 0xD8]) { "JPEG" } else { "non-PNG" };
        return Err(DataError::unsupported(file, format!("{what}: {kind} image bytes; only PNG images are read")));
    }
    let mut dec = png::Decoder::new(Cursor::new(bytes));
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec.read_info().map_err(|e| DataError::invalid(file, format!("{what}: bad PNG: {e}")))?;
    let size =
        reader.output_buffer_size().ok_or_else(|| DataError::invalid(file, format!("{what}: PNG too large")))?;
    let mut buf = vec![0; size];
    let info =
        reader.next_frame(&mut buf).map_err(|e| DataError::invalid(file, format!("{what}: bad PNG: {e}")))?;
    if info.width as usize != width || info.height as usize != height {
        return Err(DataError::invalid(
            file,
            format!("{what}: image is {}x{}, info.json declares {width}x{height}", info.width, info.height),
        ));
    }
    buf.truncate(info.buffer_size());
    let px = width * height;
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|g| [*g, *g, *g]).collect(),
        png::ColorType::GrayscaleAlpha => buf.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        png::ColorType::Indexed => {
            return Err(DataError::unsupported(file, format!("{what}: indexed PNG was not expanded")));
        }
    };
    debug_assert_eq!(rgb.len(), px * 3);
    Ok(rgb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips() {
        let rgb: Vec<u8> = (0..5 * 7 * 3).map(|i| (i * 11 % 256) as u8).collect();
        let png = encode_png(7, 5, &rgb).unwrap();
        assert_eq!(decode_png(&png, 5, 7, Path::new("f"), "x").unwrap(), rgb);
    }

    #[test]
    fn wrong_size_and_jpeg_are_named() {
        let png = encode_png(2, 2, &[0; 12]).unwrap();
        let e = decode_png(&png, 3, 2, Path::new("data/f.parquet"), "col, row 4").unwrap_err().to_string();
        assert!(e.contains("data/f.parquet") && e.contains("row 4") && e.contains("2x2"), "{e}");
        let e = decode_png(&[0xFF, 0xD8, 0xFF], 2, 2, Path::new("f"), "c").unwrap_err().to_string();
        assert!(e.contains("JPEG") && e.contains("unsupported"), "{e}");
        assert!(encode_png(2, 2, &[0; 11]).is_err());
    }
}
