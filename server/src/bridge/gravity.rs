//! Gravity feed-forward for `rt/arm_sdk`: the joint torques that hold the waist and arms against
//! gravity at the commanded pose, sent as each motor's `tau` beside its position target (what
//! Unitree's ACT deployment computes with pinocchio's RNEA at zero velocity). Without it the arms
//! sag at kp 80 by an amount a policy trained on Unitree's data never saw.
//!
//! The model is the robot's URDF, read at start (`[bridge] gravity_urdf`; off by default until
//! measured on hardware): its revolute joints (origin, axis, parent and child link) and each link's
//! mass and centre of mass. At zero velocity and acceleration recursive Newton–Euler reduces to
//! the gravity term: for joint j with world axis a_j through o_j, τ_j = −a_j · Σ_l (c_l − o_j) ×
//! m_l g over the links l below j, with g from the IMU's orientation of the root link (the
//! pelvis). Joints are matched to the G1's body slots by name (`left_elbow_joint` → slot 18).

use std::collections::HashMap;
use std::path::Path;

use crate::robot::joints::{BODY, BODY_JOINTS};

/// Gravitational acceleration, m/s² (world z up).
pub const G: f64 = 9.81;

type V3 = [f64; 3];
type M3 = [[f64; 3]; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn mul(m: &M3, v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}
fn matmul(a: &M3, b: &M3) -> M3 {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}
const IDENTITY: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// URDF `rpy`: R = Rz(yaw) · Ry(pitch) · Rx(roll).
fn rpy(r: V3) -> M3 {
    let (sr, cr) = r[0].sin_cos();
    let (sp, cp) = r[1].sin_cos();
    let (sy, cy) = r[2].sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// Rotation by `angle` about the unit `axis` (Rodrigues).
fn axis_angle(axis: V3, angle: f64) -> M3 {
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    let [x, y, z] = axis;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

/// A unit quaternion (w, x, y, z) as a rotation matrix.
pub fn quaternion(q: [f32; 4]) -> M3 {
    let [w, x, y, z] = q.map(f64::from);
    let n = (w * w + x * x + y * y + z * z).sqrt();
    if !(n.is_finite() && n > 1e-6) {
        return IDENTITY;
    }
    let (w, x, y, z) = (w / n, x / n, y / n, z / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

#[derive(Debug, Clone, PartialEq)]
struct Joint {
    parent: usize,
    child: usize,
    origin: (V3, M3),
    axis: V3,
    /// Body slot, for revolute joints the G1 has; fixed joints and unknown revolutes have none
    /// (unknown ones stay at 0).
    slot: Option<usize>,
    revolute: bool,
}

/// The arm's gravity model, from a URDF.
#[derive(Debug, Clone, PartialEq)]
pub struct GravityModel {
    /// Link masses and centres of mass (in the link frame).
    links: Vec<(f64, V3)>,
    /// Joints in an order where every parent comes before its children.
    joints: Vec<Joint>,
    root: usize,
}

fn attr<'a>(n: roxmltree::Node<'a, '_>, name: &str, what: &str) -> Result<&'a str, String> {
    n.attribute(name).ok_or_else(|| format!("{what}: no `{name}` attribute"))
}

fn triple(s: Option<&str>, what: &str, default: V3) -> Result<V3, String> {
    let Some(s) = s else { return Ok(default) };
    let v: Vec<f64> =
        s.split_whitespace().map(str::parse).collect::<Result<_, _>>().map_err(|e| format!("{what}: {e}"))?;
    match v[..] {
        [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([a, b, c]),
        _ => Err(format!("{what}: expected three numbers, found {s:?}")),
    }
}

fn origin(n: Option<roxmltree::Node<'_, '_>>, what: &str) -> Result<(V3, M3), String> {
    let Some(o) = n else { return Ok(([0.0; 3], IDENTITY)) };
    Ok((
        triple(o.attribute("xyz"), &format!("{what} origin xyz"), [0.0; 3])?,
        rpy(triple(o.attribute("rpy"), &format!("{what} origin rpy"), [0.0; 3])?),
    ))
}

impl GravityModel {
    /// Reads a URDF file.
    pub fn from_urdf_file(path: &Path) -> Result<GravityModel, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("reading the URDF {}: {e}", path.display()))?;
        Self::from_urdf(&text).map_err(|e| format!("the URDF {}: {e}", path.display()))
    }

    /// Parses a URDF document: every link's inertial mass and origin, every joint.
    pub fn from_urdf(text: &str) -> Result<GravityModel, String> {
        let doc = roxmltree::Document::parse(text).map_err(|e| format!("not XML: {e}"))?;
        let robot = doc.root_element();
        let mut index: HashMap<&str, usize> = HashMap::new();
        let mut links = Vec::new();
        for l in robot.children().filter(|n| n.has_tag_name("link")) {
            let name = attr(l, "name", "a link")?;
            let inertial = l.children().find(|n| n.has_tag_name("inertial"));
            let (mass, com) = match inertial {
                None => (0.0, [0.0; 3]),
                Some(i) => {
                    let m = i.children().find(|n| n.has_tag_name("mass"));
                    let mass: f64 = match m {
                        Some(m) => attr(m, "value", &format!("link {name} mass"))?
                            .trim()
                            .parse()
                            .map_err(|e| format!("link {name} mass: {e}"))?,
                        None => 0.0,
                    };
                    if !(mass.is_finite() && mass >= 0.0) {
                        return Err(format!("link {name}: mass {mass}: expected a finite value ≥ 0"));
                    }
                    let o = i.children().find(|n| n.has_tag_name("origin"));
                    (mass, origin(o, &format!("link {name} inertial"))?.0)
                }
            };
            index.insert(name, links.len());
            links.push((mass, com));
        }
        let mut joints = Vec::new();
        let mut has_parent = vec![false; links.len()];
        for j in robot.children().filter(|n| n.has_tag_name("joint")) {
            let name = attr(j, "name", "a joint")?;
            let ty = attr(j, "type", &format!("joint {name}"))?;
            let link = |tag: &str| -> Result<usize, String> {
                let n =
                    j.children().find(|n| n.has_tag_name(tag)).ok_or_else(|| format!("joint {name}: no <{tag}>"))?;
                let l = attr(n, "link", &format!("joint {name} {tag}"))?;
                index
                    .get(l)
                    .copied()
                    .ok_or_else(|| format!("joint {name}: {tag} link {l:?} is not a link of this URDF"))
            };
            let (parent, child) = (link("parent")?, link("child")?);
            has_parent[child] = true;
            let revolute = matches!(ty, "revolute" | "continuous");
            if !revolute && ty != "fixed" {
                return Err(format!("joint {name}: type {ty:?}: expected revolute, continuous or fixed"));
            }
            let axis = triple(
                j.children().find(|n| n.has_tag_name("axis")).and_then(|a| a.attribute("xyz")),
                &format!("joint {name} axis"),
                [1.0, 0.0, 0.0],
            )?;
            let norm = dot(axis, axis).sqrt();
            if revolute && norm < 1e-9 {
                return Err(format!("joint {name}: a zero axis"));
            }
            let slot = BODY.iter().position(|b| name.strip_suffix("_joint") == Some(b.name));
            joints.push(Joint {
                parent,
                child,
                origin: origin(j.children().find(|n| n.has_tag_name("origin")), &format!("joint {name}"))?,
                axis: scale(axis, 1.0 / norm.max(1e-9)),
                slot: slot.filter(|_| revolute),
                revolute,
            });
        }
        let roots: Vec<usize> = (0..links.len()).filter(|&l| !has_parent[l]).collect();
        let [root] = roots[..] else {
            return Err(format!("expected one root link, found {}", roots.len()));
        };
        // Order the joints from the root down.
        let mut ordered = Vec::with_capacity(joints.len());
        let mut frontier = vec![root];
        while let Some(l) = frontier.pop() {
            for j in joints.iter().filter(|j| j.parent == l) {
                frontier.push(j.child);
                ordered.push(j.clone());
            }
        }
        if ordered.len() != joints.len() {
            return Err("the joints do not form one tree".into());
        }
        Ok(GravityModel { links, joints: ordered, root })
    }

    /// Total mass of the model, kg.
    pub fn mass(&self) -> f64 {
        self.links.iter().map(|l| l.0).sum()
    }

    /// The torques (N·m, per body slot) that hold the pose `q` against gravity, with the root
    /// link oriented by `root` (world ← root; the IMU's quaternion for the pelvis).
    pub fn holding_torques(&self, q: &[f32; BODY_JOINTS], root: &M3) -> [f32; BODY_JOINTS] {
        let n = self.links.len();
        // World pose of each link frame.
        let mut pose: Vec<(V3, M3)> = vec![([0.0; 3], IDENTITY); n];
        pose[self.root] = ([0.0; 3], *root);
        // World position and axis of each joint, in joint order.
        let mut at: Vec<(V3, V3)> = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let (p, r) = pose[j.parent];
            let o = add(p, mul(&r, j.origin.0));
            let r_joint = matmul(&r, &j.origin.1);
            let angle = j.slot.map_or(0.0, |s| f64::from(q[s]));
            let r_child = if j.revolute { matmul(&r_joint, &axis_angle(j.axis, angle)) } else { r_joint };
            at.push((o, mul(&r_joint, j.axis)));
            pose[j.child] = (o, r_child);
        }
        // Each link's centre of mass in the world, times its weight.
        let g = [0.0, 0.0, -G];
        let com: Vec<(V3, V3)> =
            self.links.iter().zip(&pose).map(|(&(m, c), (p, r))| (add(*p, mul(r, c)), scale(g, m))).collect();
        // Links below each joint: walk its child's subtree.
        let mut out = [0.0f32; BODY_JOINTS];
        for (k, j) in self.joints.iter().enumerate() {
            let Some(slot) = j.slot else { continue };
            let (o, axis) = at[k];
            let mut moment = [0.0; 3];
            let mut stack = vec![j.child];
            while let Some(l) = stack.pop() {
                moment = add(moment, cross(sub(com[l].0, o), com[l].1));
                stack.extend(self.joints.iter().filter(|c| c.parent == l).map(|c| c.child));
            }
            out[slot] = (-dot(axis, moment)) as f32;
        }
        out
    }
}

/// A pelvis, a fixed torso, and a two-link "arm" on the left shoulder pitch (about y) and elbow
/// (about y), with point masses 2 kg and 1 kg at 0.3 m and 0.2 m along x (tests only).
#[cfg(test)]
pub(crate) const TEST_ARM_URDF: &str = r#"<robot name="t">
      <link name="pelvis"><inertial><mass value="10"/><origin xyz="0 0 0"/></inertial></link>
      <link name="torso"/>
      <link name="upper"><inertial><mass value="2"/><origin xyz="0.3 0 0"/></inertial></link>
      <link name="fore"><inertial><mass value="1"/><origin xyz="0.2 0 0"/></inertial></link>
      <joint name="torso_fix" type="fixed"><parent link="pelvis"/><child link="torso"/><origin xyz="0 0 0.5"/></joint>
      <joint name="left_shoulder_pitch_joint" type="revolute"><parent link="torso"/><child link="upper"/>
        <origin xyz="0 0.2 0"/><axis xyz="0 1 0"/></joint>
      <joint name="left_elbow_joint" type="revolute"><parent link="upper"/><child link="fore"/>
        <origin xyz="0.6 0 0"/><axis xyz="0 1 0"/></joint>
    </robot>"#;

#[cfg(test)]
mod tests {
    use super::*;

    const ARM: &str = TEST_ARM_URDF;

    fn slot(name: &str) -> usize {
        BODY.iter().position(|b| b.name == name).unwrap()
    }

    #[test]
    fn a_horizontal_arm_needs_the_torques_worked_out_by_hand() {
        let m = GravityModel::from_urdf(ARM).unwrap();
        assert!((m.mass() - 13.0).abs() < 1e-12);
        let (sp, el) = (slot("left_shoulder_pitch"), slot("left_elbow"));
        let q = [0.0f32; BODY_JOINTS];
        let t = m.holding_torques(&q, &IDENTITY);
        // Arm straight out along x. Gravity's moment about +y at the elbow: r × F = (0.2,0,0) ×
        // (0,0,−9.81) = (0, 1.962, 0), so the motor holds with −1.962 N·m; at the shoulder the
        // upper arm (0.3 m, 2 kg) and the forearm (0.8 m, 1 kg): −9.81 · (0.6 + 0.8) = −13.734.
        assert!((t[el] - (-1.962)).abs() < 1e-4, "elbow {}", t[el]);
        assert!((t[sp] - (-13.734)).abs() < 1e-3, "shoulder {}", t[sp]);
        // Every other slot carries nothing.
        assert_eq!(t.iter().enumerate().filter(|&(i, v)| i != sp && i != el && *v != 0.0).count(), 0);

        // Elbow bent 90° down (rotation +π/2 about y takes x to −z): the forearm hangs below it.
        let mut bent = q;
        bent[el] = std::f32::consts::FRAC_PI_2;
        let t = m.holding_torques(&bent, &IDENTITY);
        assert!(t[el].abs() < 1e-5, "a hanging forearm needs no elbow torque: {}", t[el]);
        assert!((t[sp] - (-9.81 * (0.6 + 0.6)) as f32).abs() < 1e-3, "shoulder {}", t[sp]);

        // The whole robot pitched by +π/2 about y (the arm points down): nothing to hold.
        let t = m.holding_torques(&q, &rpy([0.0, std::f64::consts::FRAC_PI_2, 0.0]));
        assert!(t[sp].abs() < 1e-4 && t[el].abs() < 1e-4, "{} {}", t[sp], t[el]);
    }

    #[test]
    fn a_quaternion_and_rpy_agree() {
        let (w, y) = ((0.3f64).cos(), (0.3f64).sin()); // 0.6 rad about y
        let a = quaternion([w as f32, 0.0, y as f32, 0.0]);
        let b = rpy([0.0, 0.6, 0.0]);
        for i in 0..3 {
            for j in 0..3 {
                assert!((a[i][j] - b[i][j]).abs() < 1e-6);
            }
        }
        assert_eq!(quaternion([0.0; 4]), IDENTITY, "an unset IMU is upright");
    }

    #[test]
    fn a_bad_urdf_is_refused_by_name() {
        let e = GravityModel::from_urdf("<robot><link name=\"a\"/><joint name=\"j\" type=\"prismatic\"><parent link=\"a\"/><child link=\"b\"/></joint></robot>").unwrap_err();
        assert!(e.contains("child link \"b\" is not a link"), "{e}");
        let e = GravityModel::from_urdf(&ARM.replace("value=\"2\"", "value=\"-2\"")).unwrap_err();
        assert!(e.contains("link upper: mass -2"), "{e}");
        let e = GravityModel::from_urdf(&ARM.replace("type=\"fixed\"", "type=\"prismatic\"")).unwrap_err();
        assert!(e.contains("joint torso_fix: type \"prismatic\""), "{e}");
        let e = GravityModel::from_urdf(&ARM.replace("xyz=\"0.6 0 0\"", "xyz=\"0.6 0\"")).unwrap_err();
        assert!(e.contains("joint left_elbow_joint origin xyz: expected three numbers"), "{e}");
        assert!(GravityModel::from_urdf("not xml").unwrap_err().contains("not XML"));
    }
}
