//! What the head camera sees, as boxes: the room (floor, the wall with its opening and frame, a
//! far wall and side walls behind the door), the door and its lever handle where physics has
//! them, and the robot's own arms and fists from the joint state. Colours and light come from the
//! episode's randomisation.

use rapier3d::glamx::{Quat, Vec3};

use super::Sim;
use super::kinematics::{FIST_RADIUS, head_camera};
use super::render::{Block, Part, Scene};
use super::world::{DOOR_HALF_HEIGHT, DOOR_HALF_THICK, DOOR_HALF_WIDTH, HANDLE_PIVOT_LOCAL, LEVER_LENGTH};
use stageact_robot::joints::Side;

const ARM: [f32; 3] = [0.22, 0.23, 0.25];
const FIST: [f32; 3] = [0.12, 0.12, 0.13];

fn shade(c: [f32; 3], k: f32) -> [f32; 3] {
    c.map(|x| (x * k).clamp(0.0, 1.0))
}

fn fixed(center: Vec3, half: Vec3, color: [f32; 3]) -> Block {
    Block { center, rotation: Quat::IDENTITY, half, color, part: Part::Room }
}

impl Sim {
    /// Fills `scene` (reusing its block list) with the head camera's view now.
    pub fn scene(&self, scene: &mut Scene) {
        let p = self.params();
        let [wall, door_color, handle_color, floor] = p.colors;
        let robot = self.robot();
        let (eye, rotation) = head_camera(&robot.base, &robot.q);
        scene.eye = eye;
        scene.rotation = rotation;
        scene.light_dir = Vec3::from(p.light.0);
        scene.light = p.light.1;
        scene.ambient = 0.35;
        scene.sky = shade(wall, 0.9);
        let b = &mut scene.blocks;
        b.clear();

        // Room: floor, the wall either side of the opening and above it, a frame, and the room
        // beyond the door (far wall and side walls) so the opening does not show the void.
        b.push(fixed(Vec3::new(0.0, 0.0, -0.01), Vec3::new(8.0, 8.0, 0.01), floor));
        for y in [2.95, -2.95] {
            b.push(fixed(Vec3::new(0.05, y, 1.25), Vec3::new(0.05, 2.5, 1.25), wall));
        }
        b.push(fixed(Vec3::new(0.05, 0.0, 2.25), Vec3::new(0.05, 0.45, 0.25), wall));
        let trim = shade(wall, 0.7);
        for y in [0.47, -0.47] {
            b.push(fixed(Vec3::new(-0.005, y, 1.0), Vec3::new(0.01, 0.025, 1.0), trim));
        }
        b.push(fixed(Vec3::new(-0.005, 0.0, 2.015), Vec3::new(0.01, 0.495, 0.015), trim));
        let beyond = shade(wall, 0.8);
        b.push(fixed(Vec3::new(4.5, 0.0, 1.25), Vec3::new(0.05, 4.0, 1.25), beyond));
        for y in [3.0, -3.0] {
            b.push(fixed(Vec3::new(2.3, y, 1.25), Vec3::new(2.2, 0.05, 1.25), beyond));
        }

        // The door, its handle rose and the lever, where physics has them.
        let [(door_pos, door_rot), (handle_pos, handle_rot)] = self.world.door_and_handle_poses();
        b.push(Block {
            center: door_pos,
            rotation: door_rot,
            half: Vec3::new(DOOR_HALF_THICK, DOOR_HALF_WIDTH, DOOR_HALF_HEIGHT),
            color: door_color,
            part: Part::Door,
        });
        let rose = door_pos + door_rot * (HANDLE_PIVOT_LOCAL + Vec3::new(0.04, 0.0, 0.0));
        b.push(Block {
            center: rose,
            rotation: door_rot,
            half: Vec3::new(0.012, 0.025, 0.06),
            color: shade(handle_color, 0.8),
            part: Part::Handle,
        });
        let spindle = door_pos + door_rot * (HANDLE_PIVOT_LOCAL + Vec3::new(0.03, 0.0, 0.0));
        b.push(Block::segment(Part::Handle, spindle, handle_pos, 0.008, handle_color));
        b.push(Block {
            center: handle_pos + handle_rot * Vec3::new(0.0, LEVER_LENGTH / 2.0, 0.0),
            rotation: handle_rot,
            half: Vec3::new(0.015, LEVER_LENGTH / 2.0, 0.012),
            color: handle_color,
            part: Part::Handle,
        });

        // The robot's arms: upper arm, forearm, fist.
        // The robot's arms: upper arm, forearm, and the fist where physics has it (it stops at what
        // it pushes against).
        let arms = robot.arm_poses();
        let fists = self.world.fist_positions();
        for side in Side::BOTH {
            let a = &arms[side.index()];
            b.push(Block::segment(Part::Robot, a.shoulder, a.elbow, 0.04, ARM));
            b.push(Block::segment(Part::Robot, a.elbow, a.wrist, 0.035, ARM));
            b.push(Block::segment(Part::Robot, a.wrist, fists[side.index()], FIST_RADIUS * 0.8, FIST));
        }
    }
}
