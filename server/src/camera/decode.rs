//! JPEG payload → RGB pixels: the image server's optional header, zune-jpeg decoding into a reused
//! buffer, and cutting the head camera (one eye of a binocular head) out of the composite frame.
//!
//! The Unitree image server concatenates every camera horizontally into one JPEG: head camera(s)
//! first, then the wrist cameras; a binocular head is one 480×1280 image, left eye in the left
//! half. Its client treats the head as binocular when the aspect ratio exceeds 2.0 and splits by
//! halves (`shared/reference/g1-interface.md` §5.1). [`CameraLayout`] says the same: how many
//! columns belong to the head (all by default) and which eye to keep.

use stageact_policy::View;
use zune_jpeg::JpegDecoder;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;

/// The image server's optional prefix (`Unit_Test` mode): `struct.pack('dI', time, frame_id)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHeader {
    /// Sender's `time.time()` at capture, seconds.
    pub timestamp: f64,
    /// Sender's frame counter.
    pub frame_id: u32,
}

/// Length of [`FrameHeader`] on the wire (native `dI`: 8 + 4 bytes, little-endian on the robot).
pub const HEADER_LEN: usize = 12;

const SOI: [u8; 2] = [0xFF, 0xD8];

/// Splits an optional 12-byte header off a payload: a payload that starts with the JPEG
/// start-of-image marker has none; one whose marker sits at byte 12 has one.
pub fn split_header(payload: &[u8]) -> (Option<FrameHeader>, &[u8]) {
    if payload.starts_with(&SOI) || payload.len() < HEADER_LEN + 2 || payload[HEADER_LEN..HEADER_LEN + 2] != SOI {
        return (None, payload);
    }
    let mut ts = [0u8; 8];
    ts.copy_from_slice(&payload[..8]);
    let mut id = [0u8; 4];
    id.copy_from_slice(&payload[8..12]);
    (Some(FrameHeader { timestamp: f64::from_le_bytes(ts), frame_id: u32::from_le_bytes(id) }), &payload[HEADER_LEN..])
}

/// Which eye of a binocular head camera to keep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Eye {
    /// The left half (what Unitree's ACT deployment feeds the policy).
    #[default]
    Left,
    /// The right half.
    Right,
    /// Both halves side by side.
    Both,
}

/// Where the head image is inside the received frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CameraLayout {
    /// Columns of the composite that belong to the head camera(s), from the left; `None` = all
    /// (no wrist cameras appended).
    pub head_columns: Option<usize>,
    /// For a binocular head (head part wider than 2:1), which eye to keep.
    pub eye: Eye,
}

/// The columns of a received frame that the policy gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    /// The first column kept.
    pub x0: usize,
    /// How many columns are kept.
    pub width: usize,
    /// Columns that belong to the head camera(s), from the left.
    pub head_width: usize,
    /// Whether the head part is binocular (wider than 2:1), so one eye was chosen.
    pub binocular: bool,
}

impl CameraLayout {
    /// Which columns of a `w`×`h` frame the policy gets, or why such a frame is refused.
    pub fn crop(&self, w: usize, h: usize) -> Result<Crop, String> {
        let head_width = match self.head_columns {
            // Wider than a binocular head (2 × 4:3 = 2.67:1): wrist cameras are appended, and
            // guessing which columns are the head would feed the policy the wrong image.
            None if w > 3 * h => {
                return Err(format!(
                    "camera frame is {w}x{h}, wider than a binocular head: the image server appends wrist cameras; \
                     say which columns are the head with --head-columns (Unitree's image server with a binocular \
                     head and two wrist cameras: --head-columns {})",
                    h * 8 / 3
                ));
            }
            None => w,
            Some(c) if c > 0 && c <= w => c,
            Some(c) => {
                return Err(format!("camera frame is {w}x{h}: head_columns {c} does not fit (expected 1..={w})"));
            }
        };
        let binocular = head_width as f64 / h.max(1) as f64 > 2.0;
        let (x0, width) = match (binocular, self.eye) {
            (true, Eye::Left) => (0, head_width / 2),
            (true, Eye::Right) => (head_width / 2, head_width / 2),
            _ => (0, head_width),
        };
        Ok(Crop { x0, width, head_width, binocular })
    }
}

/// The eye to keep for a model whose `stageact.image.views` are `views`, given what the operator
/// asked for (`--eye`, if given): a model that takes the eyes of a binocular head (`head_left`,
/// `head_right`) needs the whole head image, [`Eye::Both`], and cuts it itself; any other model
/// gets `--eye` (default the left eye). Asking a two-eye model for one eye is refused.
pub fn eye_for_model(views: &[View], asked: Option<Eye>) -> Result<Eye, String> {
    if !views.iter().any(|v| v.is_eye()) {
        return Ok(asked.unwrap_or_default());
    }
    match asked {
        None | Some(Eye::Both) => Ok(Eye::Both),
        Some(e) => Err(format!(
            "the model takes the eyes of the binocular head camera (stageact.image.views {}): --eye {} would give it \
             one; leave --eye out (the console then keeps the whole head image and the model cuts its views)",
            view_list(views),
            if e == Eye::Left { "left" } else { "right" }
        )),
    }
}

/// Why the simulator's camera cannot serve a model with these views (`None`: it can). The
/// simulator renders one monocular head camera.
pub fn simulator_refusal(views: &[View]) -> Option<String> {
    views.iter().any(|v| v.is_eye()).then(|| {
        format!(
            "the model takes the eyes of a binocular head camera (stageact.image.views {}), and the simulator renders \
             one monocular head camera: serve it on a robot with a binocular head (--robot zenoh --camera zmq://…)",
            view_list(views)
        )
    })
}

fn view_list(views: &[View]) -> String {
    format!("[{}]", views.iter().map(|v| format!("\"{}\"", v.name())).collect::<Vec<_>>().join(", "))
}

impl Crop {
    /// One line for an operator: what of a `w`×`h` frame the policy gets.
    pub fn describe(&self, w: usize, h: usize, eye: Eye) -> String {
        let head = if self.head_width == w {
            format!("{w}x{h}, all of it the head")
        } else {
            format!("{w}x{h}, head = columns 0..{} (the rest: wrist cameras, dropped)", self.head_width)
        };
        let kind = if self.binocular { "binocular" } else { "monocular" };
        let eye = match (self.binocular, eye) {
            (true, Eye::Both) | (false, _) => "the whole head image".to_owned(),
            (true, e) => format!("the {} eye", if e == Eye::Left { "left" } else { "right" }),
        };
        format!(
            "{head}; {kind} head → the policy gets {eye}: columns {}..{} ({}x{h})",
            self.x0,
            self.x0 + self.width,
            self.width
        )
    }
}

/// What one decode produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decoded {
    /// Width of the output (after cropping).
    pub width: usize,
    /// Height of the output.
    pub height: usize,
    /// Width and height of the whole JPEG.
    pub source_size: (usize, usize),
}

/// Decodes JPEG payloads into RGB, cropping per the layout, reusing its buffer.
#[derive(Debug)]
pub struct FrameDecoder {
    layout: CameraLayout,
    full: Vec<u8>,
}

impl FrameDecoder {
    /// A decoder for this layout.
    pub fn new(layout: CameraLayout) -> Self {
        FrameDecoder { layout, full: Vec::new() }
    }

    /// Decodes `jpeg` (no header) into `out` (resized to `height·width·3`). Errors name what was
    /// wrong with the payload.
    pub fn decode(&mut self, jpeg: &[u8], out: &mut Vec<u8>) -> Result<Decoded, String> {
        let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        let mut dec = JpegDecoder::new_with_options(ZCursor::new(jpeg), options);
        dec.decode_headers().map_err(|e| format!("camera frame ({} bytes): not a JPEG: {e}", jpeg.len()))?;
        let (w, h) = dec.dimensions().ok_or("camera frame: JPEG without dimensions")?;
        let size = dec.output_buffer_size().ok_or("camera frame: JPEG without an output size")?;
        if size != w * h * 3 {
            return Err(format!("camera frame: decoder output is {size} bytes, expected {w}x{h}x3"));
        }
        self.full.resize(size, 0);
        dec.decode_into(&mut self.full).map_err(|e| format!("camera frame {w}x{h}: corrupt JPEG data: {e}"))?;

        let Crop { x0, width: crop_w, .. } = self.layout.crop(w, h)?;
        out.resize(crop_w * h * 3, 0);
        if crop_w == w {
            out.copy_from_slice(&self.full);
        } else {
            for (dst, src) in out.chunks_exact_mut(crop_w * 3).zip(self.full.chunks_exact(w * 3)) {
                dst.copy_from_slice(&src[x0 * 3..(x0 + crop_w) * 3]);
            }
        }
        Ok(Decoded { width: crop_w, height: h, source_size: (w, h) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A JPEG whose left half is red and right half is blue (or one colour).
    pub(crate) fn jpeg(w: u32, h: u32, split: bool) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, _| {
            if split && x >= w / 2 { image::Rgb([0, 0, 255]) } else { image::Rgb([255, 0, 0]) }
        });
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95).encode_image(&img).unwrap();
        out
    }

    fn px(buf: &[u8], w: usize, x: usize, y: usize) -> [u8; 3] {
        let i = (y * w + x) * 3;
        [buf[i], buf[i + 1], buf[i + 2]]
    }

    fn near(a: [u8; 3], b: [u8; 3]) -> bool {
        a.iter().zip(b).all(|(&a, b)| a.abs_diff(b) < 24)
    }

    #[test]
    fn header_is_detected_by_the_jpeg_marker() {
        let j = jpeg(16, 8, false);
        assert_eq!(split_header(&j), (None, &j[..]));
        let mut with = 1234.5f64.to_le_bytes().to_vec();
        with.extend(7u32.to_le_bytes());
        with.extend(&j);
        let (h, rest) = split_header(&with);
        assert_eq!(h, Some(FrameHeader { timestamp: 1234.5, frame_id: 7 }));
        assert_eq!(rest, &j[..]);
        assert_eq!(split_header(b"garbage").0, None);
    }

    #[test]
    fn monocular_frames_decode_whole_in_rgb() {
        let mut d = FrameDecoder::new(CameraLayout::default());
        let mut out = vec![];
        let r = d.decode(&jpeg(64, 48, false), &mut out).unwrap();
        assert_eq!(r, Decoded { width: 64, height: 48, source_size: (64, 48) });
        assert_eq!(out.len(), 64 * 48 * 3);
        assert!(near(px(&out, 64, 10, 10), [255, 0, 0]), "RGB order: {:?}", px(&out, 64, 10, 10));
    }

    #[test]
    fn binocular_frames_keep_one_eye() {
        let j = jpeg(128, 48, true); // aspect 2.67: binocular
        let mut out = vec![];
        let r = FrameDecoder::new(CameraLayout::default()).decode(&j, &mut out).unwrap();
        assert_eq!((r.width, r.height), (64, 48));
        assert!(near(px(&out, 64, 60, 20), [255, 0, 0]), "left eye");
        let layout = CameraLayout { eye: Eye::Right, ..CameraLayout::default() };
        FrameDecoder::new(layout).decode(&j, &mut out).unwrap();
        assert!(near(px(&out, 64, 4, 20), [0, 0, 255]), "right eye");
        let layout = CameraLayout { eye: Eye::Both, ..CameraLayout::default() };
        assert_eq!(FrameDecoder::new(layout).decode(&j, &mut out).unwrap().width, 128);
        // Head + wrist composite: the head is the first 64 columns (monocular, 64x48).
        let layout = CameraLayout { head_columns: Some(64), ..CameraLayout::default() };
        let r = FrameDecoder::new(layout).decode(&j, &mut out).unwrap();
        assert_eq!((r.width, r.source_size), (64, (128, 48)));
        assert!(near(px(&out, 64, 63, 0), [255, 0, 0]));
    }

    /// Unitree's shipped image-server configuration: a binocular head (480×1280) with two wrist
    /// cameras beside it, 2560 px wide. Without being told where the head ends the frame is
    /// refused (it used to keep columns 0–1279, both eyes); with `--head-columns 1280` the left
    /// eye is columns 0–639.
    #[test]
    fn a_head_and_wrist_composite_needs_the_head_width_and_then_keeps_the_left_eye() {
        // 2560x480 scaled by 1/10: left eye red (0–63), right eye blue (64–127), wrists red.
        let img = image::RgbImage::from_fn(256, 48, |x, _| {
            if (64..128).contains(&x) { image::Rgb([0, 0, 255]) } else { image::Rgb([255, 0, 0]) }
        });
        let mut j = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut j, 95).encode_image(&img).unwrap();
        let mut out = vec![];
        let e = FrameDecoder::new(CameraLayout::default()).decode(&j, &mut out).unwrap_err();
        assert!(e.contains("256x48") && e.contains("--head-columns 128"), "{e}");
        let layout = CameraLayout { head_columns: Some(128), ..CameraLayout::default() };
        let r = FrameDecoder::new(layout).decode(&j, &mut out).unwrap();
        assert_eq!((r.width, r.height, r.source_size), (64, 48, (256, 48)), "the left eye only");
        assert!(near(px(&out, 64, 56, 20), [255, 0, 0]), "left eye, not the right");
        let layout = CameraLayout { head_columns: Some(128), eye: Eye::Right };
        FrameDecoder::new(layout).decode(&j, &mut out).unwrap();
        assert!(near(px(&out, 64, 8, 20), [0, 0, 255]), "right eye");
    }

    #[test]
    fn the_crop_is_described_as_the_operator_needs_it() {
        let unitree = CameraLayout { head_columns: Some(1280), eye: Eye::Left };
        let c = unitree.crop(2560, 480).unwrap();
        assert_eq!(c, Crop { x0: 0, width: 640, head_width: 1280, binocular: true });
        assert_eq!(
            c.describe(2560, 480, Eye::Left),
            "2560x480, head = columns 0..1280 (the rest: wrist cameras, dropped); binocular head → the policy gets \
             the left eye: columns 0..640 (640x480)"
        );
        let right = CameraLayout { head_columns: Some(1280), eye: Eye::Right }.crop(2560, 480).unwrap();
        assert_eq!((right.x0, right.width), (640, 640));
        let mono = CameraLayout::default().crop(640, 480).unwrap();
        assert_eq!(
            mono.describe(640, 480, Eye::Left),
            "640x480, all of it the head; monocular head → the policy gets the whole head image: columns 0..640 (640x480)"
        );
        assert!(CameraLayout::default().crop(2560, 480).unwrap_err().contains("--head-columns 1280"));
    }

    #[test]
    fn bad_payloads_are_errors_not_panics() {
        let mut d = FrameDecoder::new(CameraLayout::default());
        let mut out = vec![];
        for bad in [&b""[..], b"\xff\xd8\xff", b"not a jpeg at all"] {
            let e = d.decode(bad, &mut out).unwrap_err();
            assert!(e.contains("camera frame"), "{e}");
        }
        let j = jpeg(32, 16, false);
        // zune-jpeg may fill a truncated scan with grey rather than fail: either an error that
        // names the frame, or a whole frame of the right size.
        match d.decode(&j[..j.len() / 2], &mut out) {
            Ok(r) => assert_eq!((r.width, r.height, out.len()), (32, 16, 32 * 16 * 3)),
            Err(e) => assert!(e.starts_with("camera frame") && e.contains("JPEG"), "{e}"),
        }
        let layout = CameraLayout { head_columns: Some(100), ..CameraLayout::default() };
        let e = FrameDecoder::new(layout).decode(&j, &mut out).unwrap_err();
        assert!(e.contains("head_columns 100"), "{e}");
    }

    #[test]
    fn a_two_eye_model_gets_the_whole_head_and_refuses_one_eye_or_the_simulator() {
        let eyes = [View::HeadLeft, View::HeadRight];
        assert_eq!(eye_for_model(&eyes, None), Ok(Eye::Both));
        assert_eq!(eye_for_model(&eyes, Some(Eye::Both)), Ok(Eye::Both));
        let err = eye_for_model(&eyes, Some(Eye::Right)).unwrap_err();
        assert!(
            err.contains("--eye right would give it one") && err.contains("\"head_left\", \"head_right\""),
            "{err}"
        );
        assert_eq!(eye_for_model(&[View::Head], None), Ok(Eye::Left));
        assert_eq!(eye_for_model(&[View::Head], Some(Eye::Right)), Ok(Eye::Right));
        assert!(simulator_refusal(&eyes).is_some_and(|m| m.contains("monocular")));
        assert_eq!(simulator_refusal(&[View::Head]), None);
        // The composite Unitree's image server sends: the whole binocular head, wrists dropped.
        let layout = CameraLayout { head_columns: Some(1280), eye: Eye::Both };
        assert_eq!(layout.crop(2560, 480).unwrap(), Crop { x0: 0, width: 1280, head_width: 1280, binocular: true });
    }
}
