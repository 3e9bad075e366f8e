//! The sim world: a static, cluttered tabletop environment, task objects and
//! the robot rig, all placed in the world (table) frame: z up, the tabletop
//! at z = 0, the floor at z = -table height.

use nalgebra::Isometry3;

use super::raster::{RenderTarget, TriangleSoup, render};
use crate::geom::{Rgb, iso_from_xyz_rpy};
use crate::robot::{CameraAttach, Rig, RobotError, TriMesh};

/// What a body is, for segmentation and for the method (environment vs objects).
#[derive(Debug, Clone, PartialEq)]
pub enum BodyRole {
    /// Static environment (table, floor, wall, clutter).
    Environment,
    /// A task object with its annotation id (1..K).
    Object {
        /// Object id as in the annotation.
        id: u32,
    },
}

/// A rigid body: a triangle mesh in its own frame, placed at `world_from_body`.
#[derive(Debug, Clone)]
pub struct Body {
    /// Name (unique in the world).
    pub name: String,
    /// Role.
    pub role: BodyRole,
    /// Surface, body frame, metres.
    pub mesh: TriMesh,
    /// Flat colour.
    pub rgb: Rgb,
    /// Pose in the world frame.
    pub world_from_body: Isometry3<f64>,
}

impl Body {
    /// A body made of one box of `size` (metres) centred at `world_from_body`.
    pub fn cuboid(
        name: &str,
        role: BodyRole,
        size: [f64; 3],
        world_from_body: Isometry3<f64>,
        rgb: Rgb,
    ) -> Self {
        Self {
            name: name.into(),
            role,
            mesh: TriMesh::cuboid(size),
            rgb,
            world_from_body,
        }
    }
}

/// Dimensions of the default tabletop scene (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableSpec {
    /// Tabletop extent along world x (away from the robot).
    pub depth: f64,
    /// Tabletop extent along world y.
    pub width: f64,
    /// Height of the tabletop above the floor.
    pub height: f64,
}

impl Default for TableSpec {
    fn default() -> Self {
        Self {
            depth: 0.9,
            width: 1.2,
            height: 0.75,
        }
    }
}

/// The default environment: a table with a top and four legs, the floor, a
/// wall with a two-board shelf behind the table, and clutter on the far
/// corners of the table and on the floor. The robot stands on the -x side.
pub fn tabletop_environment(t: &TableSpec) -> Vec<Body> {
    let env = BodyRole::Environment;
    let at = |x: f64, y: f64, z: f64| iso_from_xyz_rpy([x, y, z], [0.0; 3]);
    let (hx, hy, h) = (t.depth / 2.0, t.width / 2.0, t.height);
    let wood = [176, 132, 88];
    let mut b = vec![
        Body::cuboid(
            "table_top",
            env.clone(),
            [t.depth, t.width, 0.04],
            at(0.0, 0.0, -0.02),
            wood,
        ),
        Body::cuboid(
            "floor",
            env.clone(),
            [6.0, 6.0, 0.02],
            at(0.0, 0.0, -h - 0.01),
            [120, 120, 125],
        ),
        Body::cuboid(
            "wall",
            env.clone(),
            [0.05, 4.0, 2.2],
            at(hx + 0.45, 0.0, -h + 1.1),
            [215, 212, 200],
        ),
        Body::cuboid(
            "shelf_board_low",
            env.clone(),
            [0.3, 0.9, 0.02],
            at(hx + 0.27, 0.0, -0.2),
            [150, 110, 70],
        ),
        Body::cuboid(
            "shelf_board_high",
            env.clone(),
            [0.3, 0.9, 0.02],
            at(hx + 0.27, 0.0, 0.25),
            [150, 110, 70],
        ),
        Body::cuboid(
            "shelf_side_left",
            env.clone(),
            [0.3, 0.02, 1.3],
            at(hx + 0.27, 0.45, -0.1),
            [150, 110, 70],
        ),
        Body::cuboid(
            "shelf_side_right",
            env.clone(),
            [0.3, 0.02, 1.3],
            at(hx + 0.27, -0.45, -0.1),
            [150, 110, 70],
        ),
        Body::cuboid(
            "clutter_box",
            env.clone(),
            [0.12, 0.18, 0.10],
            at(hx - 0.10, hy - 0.12, 0.05),
            [60, 90, 160],
        ),
        Body::cuboid(
            "clutter_books",
            env.clone(),
            [0.22, 0.16, 0.06],
            at(hx + 0.27, 0.15, 0.28),
            [150, 40, 40],
        ),
        Body::cuboid(
            "floor_bin",
            env.clone(),
            [0.3, 0.3, 0.4],
            at(hx + 0.1, -hy - 0.3, -h + 0.2),
            [40, 120, 70],
        ),
    ];
    let mut mug = TriMesh::cylinder(0.04, 0.1, 24);
    mug.append_transformed(&TriMesh::cuboid([0.01, 0.02, 0.06]), &at(0.045, 0.0, 0.0));
    b.push(Body {
        name: "clutter_mug".into(),
        role: env.clone(),
        mesh: mug,
        rgb: [230, 230, 230],
        world_from_body: at(hx - 0.08, -hy + 0.10, 0.05),
    });
    for (i, (sx, sy)) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)]
        .iter()
        .enumerate()
    {
        let leg = at(sx * (hx - 0.04), sy * (hy - 0.04), -0.04 - (h - 0.04) / 2.0);
        b.push(Body::cuboid(
            &format!("table_leg_{i}"),
            env.clone(),
            [0.05, 0.05, h - 0.04],
            leg,
            wood,
        ));
    }
    b
}

/// The robot in the sim: a rig placed on the floor, its joints, gripper
/// openings and lift, and its visual meshes (drawn once).
#[derive(Debug, Clone)]
pub struct SimRobot {
    /// The rig.
    pub rig: Rig,
    /// Where the mobile base stands: `world_from_mobile_base`.
    pub world_from_mobile_base: Isometry3<f64>,
    /// Lift position (metres).
    pub lift: f64,
    /// Joint vector per arm (chain order).
    pub q: Vec<Vec<f64>>,
    /// Gripper opening per arm (metres).
    pub width: Vec<f64>,
    arm_meshes: Vec<Vec<Vec<(TriMesh, Rgb)>>>,
    base_meshes: Vec<Vec<(TriMesh, Rgb)>>,
}

impl SimRobot {
    /// Places `rig` at `world_from_mobile_base`, arms at home, grippers open
    /// to half their range, lift at its default.
    pub fn new(rig: Rig, world_from_mobile_base: Isometry3<f64>) -> Result<Self, RobotError> {
        let arm_meshes = rig
            .arms
            .iter()
            .map(|a| a.model.visual_meshes(&rig.search_path))
            .collect::<Result<Vec<_>, _>>()?;
        let base_meshes = match &rig.base_model {
            Some(m) => m.visual_meshes(&rig.search_path)?,
            None => Vec::new(),
        };
        let lift = rig.lift_position(None)?;
        let q = rig.arms.iter().map(|a| a.home.clone()).collect();
        let width = rig
            .arms
            .iter()
            .map(|a| a.gripper.as_ref().map_or(0.0, |g| g.max_width / 2.0))
            .collect();
        Ok(Self {
            rig,
            world_from_mobile_base,
            lift,
            q,
            width,
            arm_meshes,
            base_meshes,
        })
    }

    /// The rig docked at the table: the mobile base on the floor (z =
    /// -table height), facing +x, centred in y, its front (chassis or arm
    /// base, whichever reaches further) 3 cm behind the table's near edge.
    pub fn docked(rig: Rig, table: &TableSpec) -> Result<Self, RobotError> {
        let lift = rig.lift_position(None)?;
        let mut front = rig
            .arms
            .iter()
            .enumerate()
            .map(|(k, _)| rig.mobile_base_from_arm_base(k, lift).translation.x + 0.05)
            .fold(f64::NEG_INFINITY, f64::max);
        if let Some(base) = &rig.base_model {
            let q = rig.base_joints(lift);
            let poses = base.link_poses(&q)?;
            for (li, parts) in base.visual_meshes(&rig.search_path)?.iter().enumerate() {
                for (mesh, _) in parts {
                    let m = crate::geom::affine_f32(&poses[li]);
                    for v in &mesh.vertices {
                        front = front.max(m.transform_point3(*v).x as f64);
                    }
                }
            }
        }
        let x = -table.depth / 2.0 - 0.03 - front;
        Self::new(rig, iso_from_xyz_rpy([x, 0.0, -table.height], [0.0; 3]))
    }

    /// `world_from_base` of arm `arm`.
    pub fn world_from_arm_base(&self, arm: usize) -> Isometry3<f64> {
        self.world_from_mobile_base * self.rig.mobile_base_from_arm_base(arm, self.lift)
    }

    /// `world_from_ee` of arm `arm` at its current joints.
    pub fn world_from_ee(&self, arm: usize) -> Result<Isometry3<f64>, RobotError> {
        Ok(self.world_from_arm_base(arm) * self.rig.arms[arm].chain.fk(&self.q[arm])?)
    }

    /// `world_from_cam` of rig camera `cam`.
    pub fn world_from_cam(&self, cam: usize) -> Result<Isometry3<f64>, RobotError> {
        match (
            &self.rig.cameras[cam].attach,
            self.rig.mobile_base_from_cam(cam, self.lift),
        ) {
            (_, Some(mb_from_cam)) => Ok(self.world_from_mobile_base * mb_from_cam),
            (CameraAttach::Wrist { arm, ee_from_cam }, None) => {
                Ok(self.world_from_ee(*arm)? * ee_from_cam)
            }
            (CameraAttach::Base { .. }, None) => Err(RobotError::InvalidArgument {
                name: "camera",
                why: format!("camera {cam} has no pose"),
            }),
        }
    }

    /// Appends the robot's triangles: arm `k` as body id `first_id + k`, the
    /// mobile base as `first_id + arms`.
    pub fn push_triangles(&self, soup: &mut TriangleSoup, first_id: u16) -> Result<(), RobotError> {
        let mut poses = Vec::new();
        for (k, arm) in self.rig.arms.iter().enumerate() {
            let full = arm.model_q(&self.q[k], self.width[k])?;
            arm.model.link_poses_into(&full, &mut poses)?;
            let world_from_root = self.world_from_arm_base(k);
            for (li, parts) in self.arm_meshes[k].iter().enumerate() {
                for (mesh, rgb) in parts {
                    soup.push_mesh(
                        mesh,
                        &(world_from_root * poses[li]),
                        first_id + k as u16,
                        *rgb,
                    );
                }
            }
        }
        if let Some(base) = &self.rig.base_model {
            let q = self.rig.base_joints(self.lift);
            base.link_poses_into(&q, &mut poses)?;
            for (li, parts) in self.base_meshes.iter().enumerate() {
                for (mesh, rgb) in parts {
                    soup.push_mesh(
                        mesh,
                        &(self.world_from_mobile_base * poses[li]),
                        first_id + self.rig.arms.len() as u16,
                        *rgb,
                    );
                }
            }
        }
        Ok(())
    }
}

/// The renderer's near plane (metres).
pub const RENDER_NEAR_M: f32 = 0.05;

/// The whole sim scene.
#[derive(Debug, Clone)]
pub struct World {
    /// Environment and object bodies; body `i` renders with id `i + 1`.
    pub bodies: Vec<Body>,
    /// The robot; its bodies follow the world bodies' ids.
    pub robot: SimRobot,
}

impl World {
    /// All triangles of the scene, world frame, with their body ids.
    pub fn triangles(&self, soup: &mut TriangleSoup) -> Result<(), RobotError> {
        soup.clear();
        for (i, b) in self.bodies.iter().enumerate() {
            soup.push_mesh(&b.mesh, &b.world_from_body, (i + 1) as u16, b.rgb);
        }
        self.robot
            .push_triangles(soup, (self.bodies.len() + 1) as u16)?;
        Ok(())
    }

    /// Renders the scene from `cam_from_world` with `intrinsics` into `target`.
    pub fn render(
        &self,
        cam_from_world: &Isometry3<f64>,
        intrinsics: &crate::camera::PinholeIntrinsics,
        soup: &mut TriangleSoup,
        target: &mut RenderTarget,
    ) -> Result<(), RobotError> {
        self.triangles(soup)?;
        render(soup, cam_from_world, intrinsics, RENDER_NEAR_M, target);
        Ok(())
    }
}
