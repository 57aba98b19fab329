//! The simulator's head camera as a user would look at it: the door and the handle are visible
//! from the start pose, the robot sees its own arm when it lifts it, and the JPEG decodes back to
//! the rendered frame. Frames are saved under `target/tmp/sim-frames/` to look at.
//!
//! Visibility is measured by difference: render the scene, render it again without the part in
//! question, and look at which pixels changed. A camera that looked the wrong way, a part drawn
//! inside out, or one hidden behind the wall would fail.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::path::PathBuf;

use rapier3d::glamx::Vec3;
use stageact_robot::Command;
use stageact_sim::render::{HEIGHT, JpegWriter, Part, Renderer, Scene, WIDTH};
use stageact_sim::world::{DOOR_HALF_HEIGHT, DOOR_HALF_WIDTH};
use stageact_sim::{DoorVariant, EpisodeParams, Sim};

fn artifacts() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-frames");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn renderer() -> Renderer {
    Renderer::new().unwrap_or_else(|e| panic!("the simulator's camera needs a graphics adapter: {e}"))
}

fn without(scene: &Scene, part: Part) -> Scene {
    let mut s = scene.clone();
    s.blocks.retain(|b| b.part != part);
    s
}

/// Pixels (x, y) where two RGBA frames differ by more than a few levels.
fn changed(a: &[u8], b: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (i, (pa, pb)) in a.chunks_exact(4).zip(b.chunks_exact(4)).enumerate() {
        let d: i32 = (0..3).map(|c| (i32::from(pa[c]) - i32::from(pb[c])).abs()).sum();
        if d > 12 {
            out.push((i % WIDTH as usize, i / WIDTH as usize));
        }
    }
    out
}

fn save(name: &str, rgba: &[u8]) {
    let mut jpeg = JpegWriter::default();
    std::fs::write(artifacts().join(name), jpeg.encode(&[], rgba).unwrap()).unwrap();
}

fn seeds_with_the_handle_in_view(n: usize) -> Vec<u64> {
    (0..200)
        .filter(|&seed| Sim::new(EpisodeParams::from_seed(seed, DoorVariant::Latched)).privileged().handle_in_view())
        .take(n)
        .collect()
}

#[test]
fn the_door_and_handle_are_visible_from_the_start_pose() {
    let mut r = renderer();
    eprintln!("adapter: {}", r.adapter());
    let seeds = seeds_with_the_handle_in_view(4);
    assert_eq!(seeds.len(), 4, "the randomisation puts the handle in view for some seeds");
    for seed in seeds {
        let sim = Sim::new(EpisodeParams::from_seed(seed, DoorVariant::Latched));
        let mut scene = Scene::default();
        sim.scene(&mut scene);
        let full = r.render(&scene).unwrap().to_vec();
        save(&format!("start-seed-{seed:03}.jpg"), &full);

        // Not blank: the frame has structure.
        let luma: Vec<f32> = full
            .chunks_exact(4)
            .map(|p| 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
            .collect();
        let mean = luma.iter().sum::<f32>() / luma.len() as f32;
        let sd = (luma.iter().map(|l| (l - mean).powi(2)).sum::<f32>() / luma.len() as f32).sqrt();
        assert!((30.0..230.0).contains(&mean) && sd > 8.0, "seed {seed}: mean {mean:.0}, sd {sd:.1}");

        // The door: sample points on its robot-side face that project into the frame land on pixels
        // that change when the door is removed.
        let door_changed = changed(&full, r.render(&without(&scene, Part::Door)).unwrap());
        let mut mask = vec![false; (WIDTH * HEIGHT) as usize];
        for &(x, y) in &door_changed {
            mask[y * WIDTH as usize + x] = true;
        }
        let (mut inside, mut hit) = (0, 0);
        for i in 1..8 {
            for j in 1..10 {
                let y = -DOOR_HALF_WIDTH + 2.0 * DOOR_HALF_WIDTH * i as f32 / 8.0;
                let z = 2.0 * DOOR_HALF_HEIGHT * j as f32 / 10.0;
                if let Some((u, v)) = scene.project(Vec3::new(-0.001, y, z)) {
                    inside += 1;
                    hit += usize::from(mask[v as usize * WIDTH as usize + u as usize]);
                }
            }
        }
        assert!(inside >= 10, "seed {seed}: only {inside} door points in the frame");
        assert!(hit * 10 >= inside * 8, "seed {seed}: the door shows at {hit} of {inside} points it projects to");

        // The handle: removing it changes a compact patch around where its tip projects.
        let handle_changed = changed(&full, r.render(&without(&scene, Part::Handle)).unwrap());
        assert!(handle_changed.len() >= 80, "seed {seed}: the handle covers {} px", handle_changed.len());
        let (tx, ty) = scene.project(sim.privileged().handle_tip).expect("the tip is in view");
        let (cx, cy) = handle_changed.iter().fold((0.0, 0.0), |(sx, sy), &(x, y)| (sx + x as f32, sy + y as f32));
        let n = handle_changed.len() as f32;
        let (cx, cy) = (cx / n, cy / n);
        assert!(
            (cx - tx).hypot(cy - ty) < 40.0,
            "seed {seed}: handle pixels centre ({cx:.0}, {cy:.0}), tip at ({tx:.0}, {ty:.0})"
        );
    }
}

#[test]
fn the_robot_sees_its_own_arm_when_it_lifts_it() {
    let mut r = renderer();
    let mut sim = Sim::new(EpisodeParams::from_seed(seeds_with_the_handle_in_view(1)[0], DoorVariant::Latched));
    let mut scene = Scene::default();
    sim.scene(&mut scene);
    let before = r.render(&scene).unwrap().to_vec();
    let hanging = changed(&before, r.render(&without(&scene, Part::Robot)).unwrap()).len();

    let mut cmd = Command { body_q: sim.privileged().q, ..Command::default() };
    cmd.body_q[15] = -1.2; // left shoulder pitch: arm forward
    cmd.body_q[18] = 0.6; // elbow
    for _ in 0..60 {
        sim.apply_command(&cmd, 0.3);
        sim.advance(1.0 / 30.0);
    }
    sim.scene(&mut scene);
    let frame = r.render(&scene).unwrap().to_vec();
    save("left-arm-forward.jpg", &frame);
    let lifted = changed(&frame, r.render(&without(&scene, Part::Robot)).unwrap()).len();
    assert!(lifted > 2000 && lifted > hanging * 4, "arm pixels: hanging {hanging}, lifted {lifted}");
}

#[test]
fn the_jpeg_decodes_back_to_the_rendered_frame() {
    let mut r = renderer();
    let sim = Sim::new(EpisodeParams::from_seed(0, DoorVariant::Latched));
    let mut scene = Scene::default();
    sim.scene(&mut scene);
    let rgba = r.render(&scene).unwrap().to_vec();
    let mut jpeg = JpegWriter::default();
    let bytes = jpeg.encode(&[], &rgba).unwrap().to_vec();
    assert!(bytes.starts_with(&[0xFF, 0xD8]) && bytes.len() > 5_000 && bytes.len() < 300_000, "{} bytes", bytes.len());
    let decoded = image::load_from_memory(&bytes).unwrap().to_rgb8();
    assert_eq!(decoded.dimensions(), (WIDTH, HEIGHT));
    let err: f64 = decoded
        .pixels()
        .zip(rgba.chunks_exact(4))
        .map(|(d, s)| (0..3).map(|c| f64::from((i16::from(d[c]) - i16::from(s[c])).abs())).sum::<f64>())
        .sum::<f64>()
        / f64::from(WIDTH * HEIGHT * 3);
    assert!(err < 3.0, "mean absolute error {err:.2} levels at quality 95");
}
