//! `stageact-jpeg`: the simulator camera's JPEG encoding, through libjpeg-turbo.
//!
//! The image server on a real G1 encodes with OpenCV's `cv2.imencode('.jpg')`, and OpenCV encodes
//! with libjpeg-turbo: quality 95, 4:2:0 chroma subsampling, the standard tables, baseline Huffman
//! coding. This crate runs the same library (libjpeg-turbo's code as vendored by the `mozjpeg`
//! crate, in its libjpeg-turbo-compatible "fastest" profile) with those settings, so that a
//! simulated frame is byte for byte the JPEG the robot would send of the same pixels — tested
//! against JPEGs that Pillow's libjpeg-turbo made (`tests/golden.rs`).
//!
//! Its SIMD encoder (built with NASM where `nasm` is installed; without it the C code: the same
//! bytes, at four to six times the cost) encodes a 640×480 frame in under a millisecond on an AVX2
//! host (BENCHMARKS.md, "Simulator"). The workspace `Cargo.toml` compiles the C library at
//! opt-level 3 in dev builds too.

use std::io;

/// Why a frame could not be encoded.
pub type EncodingError = io::Error;

/// Appends the JPEG (baseline, 4:2:0, `quality` 1–100, libjpeg's standard tables) of a
/// `width`×`height` RGBA frame to `out`. The alpha channel is ignored.
pub fn encode_rgba(out: &mut Vec<u8>, rgba: &[u8], width: u16, height: u16, quality: u8) -> Result<(), EncodingError> {
    let (w, h) = (usize::from(width), usize::from(height));
    if w == 0 || h == 0 {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, format!("a {w}×{h} frame has no pixels")));
    }
    if rgba.len() != w * h * 4 {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("a {w}×{h} RGBA frame is {} bytes, found {}", w * h * 4, rgba.len()),
        ));
    }
    let mut c = mozjpeg::Compress::new(mozjpeg::ColorSpace::JCS_EXT_RGBA);
    // libjpeg-turbo's own defaults (no trellis quantisation, no optimised Huffman tables, no
    // progressive scans), which is what OpenCV gets from `jpeg_set_defaults`.
    c.set_fastest_defaults();
    c.set_size(w, h);
    c.set_quality(f32::from(quality.clamp(1, 100)));
    let mut started = c.start_compress(out)?;
    started.write_scanlines(rgba)?;
    started.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn gradient(w: u16, h: u16) -> Vec<u8> {
        (0..usize::from(w) * usize::from(h))
            .flat_map(|i| {
                let (x, y) = (i % usize::from(w), i / usize::from(w));
                [(x * 4) as u8, (y * 5) as u8, 128, 255]
            })
            .collect()
    }

    /// A gradient comes back at its size, within a few levels, after what was already in `out`.
    #[test]
    fn a_frame_round_trips_after_the_prefix() {
        let (w, h) = (64u16, 48u16);
        let rgba = gradient(w, h);
        let mut out = b"prefix".to_vec();
        encode_rgba(&mut out, &rgba, w, h, 95).unwrap();
        assert_eq!(&out[..6], b"prefix");
        assert_eq!(&out[6..8], &[0xFF, 0xD8], "SOI");
        let mut decoder = zune_jpeg::JpegDecoder::new(io::Cursor::new(&out[6..]));
        let pixels = decoder.decode().unwrap();
        let info = decoder.info().unwrap();
        assert_eq!((info.width, info.height), (w, h));
        let worst =
            pixels.chunks(3).zip(rgba.chunks(4)).flat_map(|(a, b)| (0..3).map(move |c| a[c].abs_diff(b[c]))).max();
        assert!(worst.unwrap() <= 8, "worst channel error {worst:?}");
    }

    #[test]
    fn a_buffer_of_the_wrong_size_is_an_error_that_says_so() {
        let err = encode_rgba(&mut Vec::new(), &[0; 10], 64, 48, 90).unwrap_err();
        assert_eq!(err.to_string(), "a 64×48 RGBA frame is 12288 bytes, found 10");
        assert!(encode_rgba(&mut Vec::new(), &[], 0, 48, 90).is_err());
    }

    /// The frame is subsampled 4:2:0 (luma 2×2, both chroma 1×1 in the SOF0 segment), as
    /// OpenCV's `imencode` writes it.
    #[test]
    fn chroma_is_subsampled_four_two_zero_in_a_baseline_frame() {
        let mut out = Vec::new();
        encode_rgba(&mut out, &gradient(64, 48), 64, 48, 95).unwrap();
        let sof = out.windows(2).position(|m| m == [0xFF, 0xC0]).expect("a baseline SOF0 segment");
        // FF C0, length (2), precision, height (2), width (2), components, then 3 bytes each.
        let seg = &out[sof..];
        assert_eq!((u16::from_be_bytes([seg[5], seg[6]]), u16::from_be_bytes([seg[7], seg[8]])), (48, 64));
        assert_eq!(seg[9], 3, "components");
        let sampling: Vec<u8> = (0..3).map(|k| seg[10 + 3 * k + 1]).collect();
        assert_eq!(sampling, [0x22, 0x11, 0x11]);
    }
}
