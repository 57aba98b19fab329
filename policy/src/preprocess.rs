//! Raw camera frame → the model's normalised NCHW `image` tensor.
//!
//! A frame is packed u8 H×W×3 in RGB or BGR (the caller says which; `--bgr` on the CLI). If its
//! size differs from the contract's, it is resized first with the contract's filter — by default
//! **bilinear with PIL's antialiasing convolution** (PIL `Image.resize(BILINEAR)`, torchvision
//! `Resize(antialias=True)`), via [`fast_image_resize`](https://crates.io/crates/fast_image_resize),
//! which implements PIL's convolution filters with SIMD into a reusable buffer. It is not
//! bit-exact: its fixed-point rounding differs from PIL's by one level on some pixels (about 13 %
//! of them on the test frame; a test holds it to ±1). A model trained on PIL-resized frames
//! therefore sees inputs within 1/255 of its training pipeline; for bit-exact parity, feed frames
//! at the model's size. `cv_linear` gives OpenCV's `INTER_LINEAR` ([`ResizeFilter`]).
//!
//! Then each channel goes through a 256-entry table holding `(u8·scale − mean)/std`, computed in
//! f32 in the same order as the PyTorch pipeline, so the result is bit-identical to it. Every
//! buffer is allocated in [`ImagePreprocessor::new`] (the resizer's scratch on its first resize).
//! A two-eye model's views are cut from the head image first ([`cut_view`]; see "Two head
//! cameras" in [`crate::contract`]).

use fast_image_resize as fir;

use crate::contract::{ColorOrder, ImageSpec, ResizeFilter, View};
use crate::error::{PolicyError, Result};

/// A borrowed camera frame: packed rows of `width` pixels, 3 bytes each, no padding.
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// `height·width·3` bytes.
    pub data: &'a [u8],
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Channel order of `data`.
    pub order: ColorOrder,
}

impl<'a> Frame<'a> {
    /// An RGB frame.
    pub fn rgb(data: &'a [u8], width: usize, height: usize) -> Self {
        Frame { data, width, height, order: ColorOrder::Rgb }
    }
}

/// Cuts one eye out of a binocular head image (wider than 2:1, as the Unitree image server's
/// client decides; left eye in the left half) into `scratch`, or says why the frame has no such
/// eye. [`View::Head`] is the frame itself.
pub fn cut_view<'s>(frame: &Frame<'s>, view: View, scratch: &'s mut Vec<u8>) -> Result<Frame<'s>> {
    if view == View::Head {
        return Ok(*frame);
    }
    let (w, h) = (frame.width, frame.height);
    if frame.data.len() != w * h * 3 || h == 0 {
        return Err(PolicyError::Observation {
            field: "frame",
            expected: format!("{h}×{w}×3 = {} bytes", w * h * 3),
            found: format!("{} bytes", frame.data.len()),
        });
    }
    if w <= 2 * h {
        return Err(PolicyError::Observation {
            field: "frame",
            expected: format!(
                "a binocular head image (wider than 2:1) to cut the view `{}` from: the model takes the eyes \
                 of a binocular head camera",
                view.name()
            ),
            found: format!("{w}×{h}"),
        });
    }
    let half = w / 2;
    let x0 = if view == View::HeadLeft { 0 } else { half };
    scratch.clear();
    for row in frame.data.chunks_exact(w * 3) {
        scratch.extend_from_slice(&row[x0 * 3..(x0 + half) * 3]);
    }
    Ok(Frame { data: scratch, width: half, height: h, order: frame.order })
}

/// Converts frames into the model's image tensor layout, reusing its buffers.
pub struct ImagePreprocessor {
    spec: ImageSpec,
    resizer: fir::Resizer,
    options: fir::ResizeOptions,
    resized: Vec<u8>,
    lut: [[f32; 256]; 3],
}

impl std::fmt::Debug for ImagePreprocessor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ImagePreprocessor").field("spec", &self.spec).finish_non_exhaustive()
    }
}

impl ImagePreprocessor {
    /// Builds the tables and buffers for `spec`.
    pub fn new(spec: &ImageSpec) -> Self {
        let mut lut = [[0.0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            for (v, slot) in table.iter_mut().enumerate() {
                *slot = (v as f32 * spec.scale - spec.mean[c]) / spec.std[c];
            }
        }
        let alg = match spec.resize {
            ResizeFilter::PilBilinear => fir::ResizeAlg::Convolution(fir::FilterType::Bilinear),
            ResizeFilter::CvLinear => fir::ResizeAlg::Interpolation(fir::FilterType::Bilinear),
            ResizeFilter::Nearest => fir::ResizeAlg::Nearest,
        };
        ImagePreprocessor {
            spec: spec.clone(),
            resizer: fir::Resizer::new(),
            options: fir::ResizeOptions::new().resize_alg(alg),
            resized: vec![0; spec.height * spec.width * 3],
            lut,
        }
    }

    /// Number of f32 values one frame occupies in the tensor (3·H·W).
    pub fn tensor_len(&self) -> usize {
        3 * self.spec.height * self.spec.width
    }

    /// Resizes `frame` to the contract size and returns the packed u8 result (the frame itself
    /// when it already has that size). Exposed for tests and tools.
    pub fn resize<'f>(&'f mut self, frame: &Frame<'f>) -> Result<&'f [u8]> {
        let expected = frame.width * frame.height * 3;
        if frame.data.len() != expected || frame.width == 0 || frame.height == 0 {
            return Err(PolicyError::Observation {
                field: "frame",
                expected: format!("{}×{}×3 = {expected} bytes", frame.height, frame.width),
                found: format!("{} bytes", frame.data.len()),
            });
        }
        if frame.width == self.spec.width && frame.height == self.spec.height {
            return Ok(frame.data);
        }
        let too_big = |what: usize| {
            u32::try_from(what).map_err(|_| PolicyError::Observation {
                field: "frame",
                expected: "a size below 2^32".into(),
                found: format!("{}×{}", frame.height, frame.width),
            })
        };
        let src =
            fir::images::ImageRef::new(too_big(frame.width)?, too_big(frame.height)?, frame.data, fir::PixelType::U8x3)
                .map_err(|e| PolicyError::Observation {
                    field: "frame",
                    expected: "a packed RGB buffer".into(),
                    found: e.to_string(),
                })?;
        let mut dst = fir::images::Image::from_slice_u8(
            self.spec.width as u32,
            self.spec.height as u32,
            &mut self.resized,
            fir::PixelType::U8x3,
        )
        .map_err(|e| PolicyError::Observation {
            field: "frame",
            expected: "a resizable frame".into(),
            found: e.to_string(),
        })?;
        self.resizer.resize(&src, &mut dst, &self.options).map_err(|e| PolicyError::Observation {
            field: "frame",
            expected: "a resizable frame".into(),
            found: e.to_string(),
        })?;
        Ok(&self.resized)
    }

    /// Writes `frame` as normalised NCHW (`out.len() == 3·H·W`, channels in the contract's order).
    pub fn process(&mut self, frame: &Frame<'_>, out: &mut [f32]) -> Result<()> {
        let hw = self.spec.height * self.spec.width;
        if out.len() != 3 * hw {
            return Err(PolicyError::Observation {
                field: "frame",
                expected: format!("an output buffer of {} values", 3 * hw),
                found: format!("{}", out.len()),
            });
        }
        // Which source byte feeds model channel c.
        let swap = frame.order != self.spec.color;
        let src_of = |c: usize| if swap { 2 - c } else { c };
        let lut = self.lut;
        let pixels = self.resize(frame)?;
        let (r, rest) = out.split_at_mut(hw);
        let (g, b) = rest.split_at_mut(hw);
        let (s0, s1, s2) = (src_of(0), src_of(1), src_of(2));
        for (i, px) in pixels.chunks_exact(3).enumerate() {
            r[i] = lut[0][px[s0] as usize];
            g[i] = lut[1][px[s1] as usize];
            b[i] = lut[2][px[s2] as usize];
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(h: usize, w: usize) -> ImageSpec {
        ImageSpec {
            camera: None,
            views: vec![View::Head],
            height: h,
            width: w,
            color: ColorOrder::Rgb,
            scale: 1.0 / 255.0,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            resize: ResizeFilter::PilBilinear,
        }
    }

    #[test]
    fn normalises_into_planes_and_swaps_bgr() {
        let mut pre = ImagePreprocessor::new(&spec(1, 2));
        let rgb = [255u8, 0, 10, 0, 128, 255];
        let mut out = [0.0; 6];
        pre.process(&Frame::rgb(&rgb, 2, 1), &mut out).unwrap();
        let f = |v: u8, c: usize| (v as f32 * (1.0 / 255.0) - [0.485, 0.456, 0.406][c]) / [0.229, 0.224, 0.225][c];
        assert_eq!(out, [f(255, 0), f(0, 0), f(0, 1), f(128, 1), f(10, 2), f(255, 2)]);
        let bgr = [10u8, 0, 255, 255, 128, 0];
        let mut out_bgr = [0.0; 6];
        pre.process(&Frame { data: &bgr, width: 2, height: 1, order: ColorOrder::Bgr }, &mut out_bgr).unwrap();
        assert_eq!(out, out_bgr);
    }

    #[test]
    fn refuses_a_buffer_of_the_wrong_length() {
        let mut pre = ImagePreprocessor::new(&spec(2, 2));
        let err = pre.process(&Frame::rgb(&[0; 11], 2, 2), &mut [0.0; 12]).unwrap_err();
        assert_eq!(err.to_string(), "observation `frame`: expected 2×2×3 = 12 bytes, found 11 bytes");
    }

    #[test]
    fn cuts_each_eye_from_a_binocular_frame_and_refuses_a_monocular_one() {
        // 6×2: the left eye red, the right eye blue.
        let px = |x: usize| if x < 3 { [255u8, 0, 0] } else { [0, 0, 255] };
        let data: Vec<u8> = (0..2).flat_map(|_| (0..6).flat_map(px)).collect();
        let frame = Frame::rgb(&data, 6, 2);
        let mut scratch = Vec::new();
        let left = cut_view(&frame, View::HeadLeft, &mut scratch).unwrap();
        assert_eq!((left.width, left.height), (3, 2));
        assert!(left.data.chunks(3).all(|p| p == [255, 0, 0]), "{:?}", left.data);
        let mut scratch = Vec::new();
        let right = cut_view(&frame, View::HeadRight, &mut scratch).unwrap();
        assert!(right.data.chunks(3).all(|p| p == [0, 0, 255]), "{:?}", right.data);
        assert_eq!(cut_view(&frame, View::Head, &mut scratch).unwrap().width, 6);
        let mono = vec![0u8; 4 * 3 * 3];
        let err = cut_view(&Frame::rgb(&mono, 4, 3), View::HeadLeft, &mut scratch).unwrap_err().to_string();
        assert!(err.contains("binocular") && err.contains("head_left") && err.contains("found 4×3"), "{err}");
    }

    #[test]
    fn resizes_a_uniform_frame_to_the_same_colour() {
        let mut pre = ImagePreprocessor::new(&spec(3, 4));
        let big: Vec<u8> = std::iter::repeat_n([200u8, 100, 50], 12 * 16).flatten().collect();
        let small = pre.resize(&Frame::rgb(&big, 16, 12)).unwrap();
        assert_eq!(small.len(), 3 * 4 * 3);
        assert!(small.chunks(3).all(|p| p == [200, 100, 50]));
    }
}
