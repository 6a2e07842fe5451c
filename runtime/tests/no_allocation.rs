//! The geometry functions allocate nothing: proved with a counting global allocator.
//!
//! Only allocations made by the measuring thread while counting is on are counted, so the test
//! harness's own threads cannot disturb the count.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use flowactor_runtime::alloc_counter::{CountingAllocator, count};
use flowactor_runtime::geometry::{
    DepthImage, DepthRange, InvalidDepth, PinholeCamera, Workspace, lift_point_map, quat_xyzw_to_rot6d,
    rot6d_to_quat_xyzw, unproject,
};
use half::f16;
use nalgebra::{Matrix3, Matrix4, Point3};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn the_counter_sees_allocations() {
    let (v, n) = count(|| vec![1u8; 1024]);
    assert_eq!(v.len(), 1024);
    assert!(n >= 1, "the counting allocator must observe a Vec allocation");
}

#[test]
fn geometry_allocates_nothing() {
    let (w, h) = (256usize, 256usize);
    let k = Matrix3::new(158.0f32, 0.0, 127.5, 0.0, 158.0, 127.5, 0.0, 0.0, 1.0);
    let mut e = Matrix4::identity();
    e[(2, 3)] = 0.8;
    let cam = PinholeCamera::new(w, h, &k, &e).unwrap();
    let range = DepthRange::new(0.0, 2.0).unwrap();
    let ws = Workspace::new([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]).unwrap();
    let depth_f32: Vec<f32> = (0..w * h).map(|i| 0.5 + (i % 97) as f32 * 0.01).collect();
    let depth_f16: Vec<f16> = depth_f32.iter().map(|d| f16::from_f32(*d)).collect();
    let depth_mm: Vec<u16> = depth_f32.iter().map(|d| (d * 1000.0) as u16).collect();
    let mut points = vec![0.0f32; 3 * w * h];
    let mut tokens = vec![0.0f32; 3 * (w / 8) * (h / 8)];

    let (result, n) = count(|| -> Result<(), flowactor_runtime::geometry::GeometryError> {
        for depth in [
            DepthImage::F32Metres(&depth_f32),
            DepthImage::F16Metres(&depth_f16),
            DepthImage::U16Millimetres(&depth_mm),
        ] {
            for rule in [InvalidDepth::FarPlane, InvalidDepth::CameraOrigin] {
                unproject(&cam, depth, range, rule, &mut points)?;
            }
        }
        lift_point_map(&points, h, w, 8, &mut tokens)?;
        ws.normalize_in_place(&mut tokens)?;
        ws.denormalize_in_place(&mut tokens)?;
        let _ = ws.normalize(&Point3::new(0.1, 0.2, 0.3));
        let r6 = quat_xyzw_to_rot6d([0.1, 0.2, 0.3, 0.9])?;
        let _ = rot6d_to_quat_xyzw(r6)?;
        // Errors allocate nothing either: the control loop may hit them every step.
        assert!(
            unproject(&cam, DepthImage::F32Metres(&depth_f32[1..]), range, InvalidDepth::FarPlane, &mut points)
                .is_err()
        );
        assert!(rot6d_to_quat_xyzw([0.0; 6]).is_err());
        Ok(())
    });
    result.unwrap();
    assert_eq!(n, 0, "geometry functions made {n} heap allocations");
}
