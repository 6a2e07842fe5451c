//! The geometry core against the official 3DFA implementation (shared/fixtures/3dfa-reference).

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod support;

use flowactor_runtime::geometry::{DepthImage, DepthRange, InvalidDepth, PinholeCamera, lift_point_map, unproject};
use half::f16;
use nalgebra::{Matrix3, Matrix4};
use support::{reference_case, rel_l2, tensor_f32};

struct Case {
    depth: Vec<f32>,
    k: Matrix3<f32>,
    e: Matrix4<f32>,
    pcd: Vec<f32>,
    scene_xyz: Vec<f32>,
    h: usize,
    w: usize,
}

fn load() -> Case {
    let bytes = std::fs::read(reference_case("cam1-keypose")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (depth, ds) = tensor_f32(&st, "input.depth");
    let (k, _) = tensor_f32(&st, "input.intrinsics");
    let (e, _) = tensor_f32(&st, "input.extrinsics");
    let (pcd, ps) = tensor_f32(&st, "input.pcd");
    let (scene_xyz, _) = tensor_f32(&st, "encoder.scene_xyz");
    assert_eq!(ds, [1, 1, 256, 256]);
    assert_eq!(ps, [1, 1, 3, 256, 256]);
    Case { depth, k: Matrix3::from_row_slice(&k), e: Matrix4::from_row_slice(&e), pcd, scene_xyz, h: ds[2], w: ds[3] }
}

#[test]
fn unprojecting_the_reference_depth_reproduces_its_point_cloud() {
    flowactor_runtime::needs_reference_cases!();
    let c = load();
    let cam = PinholeCamera::new(c.w, c.h, &c.k, &c.e).unwrap();
    let mut out = vec![0.0f32; 3 * c.h * c.w];
    let range = DepthRange::new(0.0, 100.0).unwrap();
    let stats = unproject(&cam, DepthImage::F32Metres(&c.depth), range, InvalidDepth::CameraOrigin, &mut out).unwrap();
    assert_eq!(stats.invalid, 0, "the reference depth has no holes");
    let err = rel_l2(&out, &c.pcd);
    assert!(err < 1e-5, "relative L2 error {err:.3e} against input.pcd");
}

#[test]
fn f16_and_millimetre_depth_agree_with_f32_to_their_quantisation() {
    flowactor_runtime::needs_reference_cases!();
    let c = load();
    let cam = PinholeCamera::new(c.w, c.h, &c.k, &c.e).unwrap();
    let range = DepthRange::new(0.0, 60.0).unwrap();
    let mut reference = vec![0.0f32; 3 * c.h * c.w];
    unproject(&cam, DepthImage::F32Metres(&c.depth), range, InvalidDepth::FarPlane, &mut reference).unwrap();
    let half: Vec<f16> = c.depth.iter().map(|d| f16::from_f32(*d)).collect();
    let mm: Vec<u16> = c.depth.iter().map(|d| (d * 1000.0).round() as u16).collect();
    for (name, depth, tol) in
        [("f16", DepthImage::F16Metres(&half), 1e-3), ("u16 mm", DepthImage::U16Millimetres(&mm), 2e-3)]
    {
        let mut out = vec![0.0f32; 3 * c.h * c.w];
        unproject(&cam, depth, range, InvalidDepth::FarPlane, &mut out).unwrap();
        let err = rel_l2(&out, &reference);
        assert!(err < tol, "{name}: relative L2 error {err:.3e}");
    }
}

#[test]
fn lifting_the_reference_point_cloud_reproduces_the_token_positions() {
    flowactor_runtime::needs_reference_cases!();
    let c = load();
    let mut tokens = vec![0.0f32; c.scene_xyz.len()];
    lift_point_map(&c.pcd, c.h, c.w, 8, &mut tokens).unwrap();
    let err = rel_l2(&tokens, &c.scene_xyz);
    assert!(err < 1e-5, "relative L2 error {err:.3e} against encoder.scene_xyz");
}
