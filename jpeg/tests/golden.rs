//! The simulator's JPEGs are libjpeg-turbo's, byte for byte: two test cards encoded here against
//! the JPEGs Pillow's libjpeg-turbo made of the same pixels (`tests/golden/make.py`), with the
//! settings OpenCV's `imencode` uses on the robot's image server.

#![allow(clippy::unwrap_used)]

/// The test card of `golden/make.py`, as RGBA (the same integer formula).
fn card(w: usize, h: usize) -> Vec<u8> {
    let mut px = Vec::with_capacity(w * h * 4);
    for y in 0..h {
        for x in 0..w {
            let (mut r, mut g, mut b) = ((x * 255) / (w - 1).max(1), (y * 255) / (h - 1).max(1), 96);
            if (x / 40 + y / 30) % 3 == 0 {
                (r, g, b) = (200, 60 + (x % 7) * 10, 40);
            }
            if (100..140).contains(&y) && x % 4 < 2 {
                (r, g, b) = (250, 250, 250);
            }
            px.extend([r as u8, g as u8, b as u8, 255]);
        }
    }
    px
}

fn check(w: u16, h: u16) {
    let want = std::fs::read(format!("{}/tests/golden/card_{w}x{h}_q95.jpg", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let mut got = Vec::new();
    stageact_jpeg::encode_rgba(&mut got, &card(w.into(), h.into()), w, h, 95).unwrap();
    let first = got.iter().zip(&want).position(|(a, b)| a != b);
    assert!(
        got == want,
        "{w}×{h}: {} bytes against libjpeg-turbo's {}, first difference at byte {first:?}",
        got.len(),
        want.len()
    );
}

#[test]
fn a_frame_is_the_jpeg_libjpeg_turbo_makes_at_opencvs_settings() {
    check(320, 240);
}

#[test]
fn a_frame_of_partial_blocks_is_too() {
    check(50, 38);
}
