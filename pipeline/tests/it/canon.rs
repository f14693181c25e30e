//! Canonicalisation against its defining property: posing MANO with the canonical
//! parameters gives the world hand seen from the object frame.

use crate::common;

use common::fixture;
use nalgebra::{Matrix3, Vector3};
use pipeline::hand::{ForwardOptions, HandParams, LoadOptions, ManoModel, Orient, Pose, Side, rodrigues};
use pipeline::stages::canon::{self, ObjectPose};

fn lcg(state: &mut u64) -> f64 {
    *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    ((*state >> 11) as f64) / (1u64 << 53) as f64 * 2.0 - 1.0
}

#[test]
fn canonical_hand_is_the_world_hand_in_the_object_frame() {
    let model =
        ManoModel::load(&fixture("mano/mano.npz"), &LoadOptions { side: Some(Side::Right), ..LoadOptions::default() })
            .unwrap();
    let options = ForwardOptions { fingertip_vertices: [5, 10, 15, 20, 25], ..ForwardOptions::default() };
    let mut state = 42u64;
    for _ in 0..25 {
        let betas: Vec<f64> = (0..10).map(|_| lcg(&mut state)).collect();
        let root = rodrigues([lcg(&mut state) * 3.0, lcg(&mut state) * 3.0, lcg(&mut state) * 3.0]);
        let transl = Vector3::new(lcg(&mut state), lcg(&mut state), lcg(&mut state));
        let pose: Vec<f64> = (0..45).map(|_| lcg(&mut state) * 0.5).collect();
        let object = ObjectPose {
            rotation: rodrigues([lcg(&mut state) * 3.0, lcg(&mut state) * 3.0, lcg(&mut state) * 3.0]),
            translation: Vector3::new(lcg(&mut state), lcg(&mut state), lcg(&mut state)) * 2.0,
            articulation: 0.0,
        };
        let world = model
            .forward(
                &HandParams {
                    betas: betas.clone(),
                    global_orient: Orient::Matrix(root),
                    hand_pose: Pose::AxisAngle(pose.clone()),
                    transl: transl.into(),
                },
                &options,
            )
            .unwrap();
        let j0 = Vector3::from(model.rest_joints(&betas).unwrap()[0]);
        let (root_c, transl_c) = canon::canonical_root(&object, &root, &transl, &j0);
        let canonical = model
            .forward(
                &HandParams {
                    betas,
                    global_orient: Orient::Matrix(root_c),
                    hand_pose: Pose::AxisAngle(pose),
                    transl: transl_c.into(),
                },
                &options,
            )
            .unwrap();
        for (w, c) in world.vertices.iter().zip(&canonical.vertices) {
            let expected = object.rotation.transpose() * (Vector3::from(*w) - object.translation);
            assert!((expected - Vector3::from(*c)).norm() < 1e-10, "{expected:?} vs {c:?}");
        }
    }
}

#[test]
fn integrating_the_motion_gives_back_the_trajectory() {
    let mut state = 5u64;
    let poses: Vec<ObjectPose> = (0..60)
        .map(|l| {
            let t = l as f64 / 10.0;
            ObjectPose {
                rotation: rodrigues([t.sin(), 0.3 * t, lcg(&mut state) * 0.1]),
                translation: Vector3::new(t, t * t * 0.1, lcg(&mut state)),
                articulation: 0.5 * t.sin(),
            }
        })
        .collect();
    let motion = canon::object_motion(&poses);
    assert_eq!(motion[0].linear_velocity, [0.0; 3]);
    assert_eq!(motion[0].articulation_velocity, 0.0);
    assert!((pipeline::geometry::rotation::decode(&motion[0].angular_velocity) - Matrix3::identity()).norm() < 1e-15);
    let back = canon::integrate(&poses[0], &motion);
    for (a, b) in poses.iter().zip(&back) {
        assert!((a.rotation - b.rotation).norm() < 1e-9);
        assert!((a.translation - b.translation).norm() < 1e-9);
        assert!((a.articulation - b.articulation).abs() < 1e-12);
    }
}
