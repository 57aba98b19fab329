//! `stageact-jpeg`: the simulator camera's JPEG encoding as one non-generic function.
//!
//! jpeg-encoder's `Encoder<W>` is generic over its writer, so its encoding loop is compiled in
//! whichever crate names `W`, at that crate's opt-level. Named from the server, a dev build ran
//! it unoptimised at 21 ms a 640×480 frame (3 ms in release), which held the debug simulator
//! camera under 30 fps. Here `W` is fixed, and the workspace `Cargo.toml` compiles this crate at
//! opt-level 3 in dev, as it does jpeg-encoder itself.

pub use jpeg_encoder::EncodingError;

/// Appends the JPEG (baseline, 4:2:0, `quality` 1–100) of a `width`×`height` RGBA frame to `out`.
pub fn encode_rgba(out: &mut Vec<u8>, rgba: &[u8], width: u16, height: u16, quality: u8) -> Result<(), EncodingError> {
    jpeg_encoder::Encoder::new(out, quality.clamp(1, 100)).encode(rgba, width, height, jpeg_encoder::ColorType::Rgba)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// A gradient comes back at its size, within a few levels, after what was already in `out`.
    #[test]
    fn a_frame_round_trips_after_the_prefix() {
        let (w, h) = (64u16, 48u16);
        let rgba: Vec<u8> = (0..usize::from(w) * usize::from(h))
            .flat_map(|i| {
                let (x, y) = (i % usize::from(w), i / usize::from(w));
                [(x * 4) as u8, (y * 5) as u8, 128, 255]
            })
            .collect();
        let mut out = b"prefix".to_vec();
        encode_rgba(&mut out, &rgba, w, h, 95).unwrap();
        assert_eq!(&out[..6], b"prefix");
        assert_eq!(&out[6..8], &[0xFF, 0xD8], "SOI");
        let mut decoder = zune_jpeg::JpegDecoder::new(std::io::Cursor::new(&out[6..]));
        let pixels = decoder.decode().unwrap();
        let info = decoder.info().unwrap();
        assert_eq!((info.width, info.height), (w, h));
        let worst =
            pixels.chunks(3).zip(rgba.chunks(4)).flat_map(|(a, b)| (0..3).map(move |c| a[c].abs_diff(b[c]))).max();
        assert!(worst.unwrap() <= 8, "worst channel error {worst:?}");
    }

    #[test]
    fn a_short_buffer_is_an_error() {
        assert!(encode_rgba(&mut Vec::new(), &[0; 10], 64, 48, 90).is_err());
    }
}
