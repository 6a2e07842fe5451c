//! Property tests of the geometry core: rotation round trips, normalisation, unprojection.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use flowactor_runtime::geometry::{
    DepthImage, DepthRange, InvalidDepth, PinholeCamera, Workspace, matrix_to_quat_xyzw, quat_xyzw_to_matrix,
    quat_xyzw_to_rot6d, rot6d_to_matrix, rot6d_to_quat_xyzw, unproject,
};
use nalgebra::{Matrix3, Matrix4, Point3, Rotation3, UnitQuaternion, Vector3};
use proptest::prelude::*;

fn quaternion() -> impl Strategy<Value = [f32; 4]> {
    prop::array::uniform4(-1.0f32..1.0).prop_filter("non-zero", |q| q.iter().map(|x| x * x).sum::<f32>() > 1e-2)
}

fn same_up_to_sign(a: [f32; 4], b: [f32; 4], tol: f32) -> bool {
    let plus = a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol);
    let minus = a.iter().zip(b).all(|(x, y)| (x + y).abs() < tol);
    plus || minus
}

fn unit(q: [f32; 4]) -> [f32; 4] {
    let n = q.iter().map(|x| x * x).sum::<f32>().sqrt();
    q.map(|x| x / n)
}

proptest! {
    #[test]
    fn quaternion_to_6d_and_back_is_the_same_rotation(q in quaternion()) {
        let back = rot6d_to_quat_xyzw(quat_xyzw_to_rot6d(q).unwrap()).unwrap();
        prop_assert!(same_up_to_sign(back, unit(q), 1e-5), "{q:?} -> {back:?}");
        // Canonical sign: w >= 0.
        prop_assert!(back[3] >= 0.0);
    }

    #[test]
    fn matrices_are_orthonormal_rotations(q in quaternion()) {
        let m = quat_xyzw_to_matrix(q).unwrap().cast::<f64>();
        prop_assert!((m.transpose() * m - Matrix3::identity()).abs().max() < 1e-5);
        prop_assert!((m.determinant() - 1.0).abs() < 1e-5);
        // Agrees with nalgebra (which stores w first).
        let u = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]));
        let reference = u.to_rotation_matrix().into_inner();
        prop_assert!((quat_xyzw_to_matrix(q).unwrap() - reference).abs().max() < 1e-5);
        prop_assert!(same_up_to_sign(matrix_to_quat_xyzw(&reference).unwrap(), unit(q), 1e-5));
    }

    #[test]
    fn gram_schmidt_orthonormalises_any_non_degenerate_6d(r in prop::array::uniform6(-2.0f32..2.0)) {
        let c1 = Vector3::new(r[0], r[1], r[2]);
        let c2 = Vector3::new(r[3], r[4], r[5]);
        prop_assume!(c1.norm() > 1e-2 && c1.normalize().cross(&c2).norm() > 1e-2);
        let m = rot6d_to_matrix(r).unwrap().cast::<f64>();
        prop_assert!((m.transpose() * m - Matrix3::identity()).abs().max() < 1e-5);
        prop_assert!((m.determinant() - 1.0).abs() < 1e-5);
        // The first column keeps c1's direction; the second lies in the plane of c1 and c2.
        prop_assert!((m.column(0) - c1.normalize().cast::<f64>()).norm() < 1e-5);
        prop_assert!(m.column(2).dot(&c2.cast::<f64>()).abs() < 1e-4);
    }

    #[test]
    fn normalising_then_unnormalising_returns_the_position(
        lo in prop::array::uniform3(-2.0f32..0.0),
        span in prop::array::uniform3(0.1f32..3.0),
        p in prop::array::uniform3(-3.0f32..3.0),
    ) {
        let hi = [lo[0] + span[0], lo[1] + span[1], lo[2] + span[2]];
        let ws = Workspace::new(lo, hi).unwrap();
        let p = Point3::from(p);
        let back = ws.denormalize(&ws.normalize(&p));
        prop_assert!((back - p).norm() < 1e-4);
        // The bounds map to -1 and +1.
        prop_assert!((ws.normalize(&Point3::from(lo)) - Point3::new(-1.0, -1.0, -1.0)).norm() < 1e-5);
        prop_assert!((ws.normalize(&Point3::from(hi)) - Point3::new(1.0, 1.0, 1.0)).norm() < 1e-5);
    }

    /// A camera looking at a known world plane: every unprojected pixel lies on that plane.
    #[test]
    fn unprojecting_a_rendered_plane_lands_on_the_plane(
        axis in prop::array::uniform3(-1.0f64..1.0),
        angle in -0.5f64..0.5,
        height in 0.4f64..1.5,
        plane_z in -0.2f64..0.2,
        f in 80.0f64..400.0,
    ) {
        let (w, h) = (32usize, 24usize);
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        // Start looking straight down (OpenCV axes), then tilt a little about a random axis.
        let down = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let tilt = match nalgebra::Unit::try_new(Vector3::from(axis), 1e-3) {
            Some(a) => Rotation3::from_axis_angle(&a, angle).into_inner(),
            None => Matrix3::identity(),
        };
        let r = tilt * down;
        let c = Vector3::new(0.1, -0.2, height + plane_z);
        let mut e = Matrix4::identity();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        e.fixed_view_mut::<3, 1>(0, 3).copy_from(&c);
        let k = Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0);
        // Ray-plane intersection: depth along the optical axis of each pixel's ray.
        let mut depth = vec![0.0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                let ray_cam = Vector3::new((u as f64 - cx) / f, (v as f64 - cy) / f, 1.0);
                let ray = r * ray_cam;
                depth[v * w + u] = ((plane_z - c.z) / ray.z) as f32;
            }
        }
        let cam = PinholeCamera::new(w, h, &k.cast(), &e.cast()).unwrap();
        let mut out = vec![0.0f32; 3 * w * h];
        let stats = unproject(&cam, DepthImage::F32Metres(&depth), DepthRange::new(0.0, 10.0).unwrap(), InvalidDepth::FarPlane, &mut out).unwrap();
        prop_assert_eq!(stats.invalid, 0);
        for z in &out[2 * w * h..] {
            prop_assert!((f64::from(*z) - plane_z).abs() < 1e-4, "z = {z}, plane at {plane_z}");
        }
    }

    /// Invalid depth of any kind never produces a NaN, and is counted.
    #[test]
    fn invalid_depth_never_produces_nan(depth in prop::collection::vec(prop_oneof![
        Just(0.0f32), Just(f32::NAN), Just(f32::INFINITY), Just(-1.0f32), Just(50.0f32), 0.1f32..3.0
    ], 16), origin_rule in any::<bool>()) {
        let k = Matrix3::new(10.0f32, 0.0, 1.5, 0.0, 10.0, 1.5, 0.0, 0.0, 1.0);
        let cam = PinholeCamera::new(4, 4, &k, &Matrix4::identity()).unwrap();
        let rule = if origin_rule { InvalidDepth::CameraOrigin } else { InvalidDepth::FarPlane };
        let mut out = vec![0.0f32; 48];
        let stats = unproject(&cam, DepthImage::F32Metres(&depth), DepthRange::new(0.0, 5.0).unwrap(), rule, &mut out).unwrap();
        prop_assert!(out.iter().all(|x| x.is_finite()));
        let expected_invalid = depth.iter().filter(|d| !(**d > 0.0 && **d <= 5.0)).count();
        prop_assert_eq!(stats.invalid, expected_invalid);
        // Far-plane rule: invalid pixels sit at depth = far, i.e. z = 5 in the camera frame.
        if !origin_rule {
            for (i, d) in depth.iter().enumerate() {
                if !(*d > 0.0 && *d <= 5.0) {
                    prop_assert!((out[32 + i] - 5.0).abs() < 1e-5);
                }
            }
        }
    }
}

#[test]
fn wrong_buffer_sizes_and_bad_calibration_are_errors() {
    let k = Matrix3::new(10.0f32, 0.0, 1.5, 0.0, 10.0, 1.5, 0.0, 0.0, 1.0);
    let cam = PinholeCamera::new(4, 4, &k, &Matrix4::identity()).unwrap();
    let range = DepthRange::new(0.0, 5.0).unwrap();
    let depth = [1.0f32; 16];
    let mut short = [0.0f32; 47];
    let err = unproject(&cam, DepthImage::F32Metres(&depth), range, InvalidDepth::FarPlane, &mut short).unwrap_err();
    assert!(err.to_string().contains("point map"), "{err}");
    let err = unproject(&cam, DepthImage::F32Metres(&depth[..15]), range, InvalidDepth::FarPlane, &mut [0.0; 48])
        .unwrap_err();
    assert!(err.to_string().contains("depth image"), "{err}");
    let bad_k = Matrix3::new(-10.0f32, 0.0, 1.5, 0.0, 10.0, 1.5, 0.0, 0.0, 1.0);
    assert!(PinholeCamera::new(4, 4, &bad_k, &Matrix4::identity()).unwrap_err().to_string().contains("focal"));
    let mut skewed = Matrix4::identity();
    skewed[(0, 1)] = 0.3;
    assert!(PinholeCamera::new(4, 4, &k, &skewed).unwrap_err().to_string().contains("orthonormal"));
    assert!(DepthRange::new(2.0, 1.0).is_err());
    assert!(Workspace::new([0.0; 3], [1.0, 0.0, 1.0]).is_err());
}
