//! `flowactor demo`: the main job on an embedded default.
//!
//! 1. Validate every configuration under `configs/`.
//! 2. Render a synthetic RGB-D-free depth image of a table and a 4 cm cube from the simulated
//!    ALOHA's `top` camera (ray casting, so the true world point of every pixel is known), punch
//!    sensor-like holes in it, and run it through the geometry core exactly as the policy will:
//!    unprojection, lifting to the token grid, workspace normalisation.
//! 3. If the official reference case is present (`shared/` beside the checkout, or
//!    `$FLOWACTOR_SHARED`), check unprojection and lifting against it.
//!
//! 4. and 5. ([`policy_loop`]): the committed policy on recorded frames through the bridge,
//!    and in closed loop in the simulated ALOHA when its Python environment exists.
//!
//! It prints what happened and fails if any check does.

pub mod policy_loop;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use flowactor_runtime::config::{RobotConfig, load};
use flowactor_runtime::geometry::{
    DepthImage, DepthRange, InvalidDepth, Workspace, lift_point_map, token_grid, unproject,
};
use nalgebra::{Matrix3, Matrix4, Vector3};

/// Half extent of the synthetic cube (the transfer-cube task's box is about this size).
const CUBE_HALF: f64 = 0.02;

/// The result of a demo run, for tests and for printing.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub configs_checked: usize,
    pub synthetic_max_error_m: f64,
    pub synthetic_invalid_pixels: usize,
    pub cube_tokens: usize,
    pub tokens: usize,
    pub unproject_median_us: f64,
    pub lift_median_us: f64,
    /// Relative L2 errors against the reference case (unprojection, lifting), when present.
    pub reference: Option<(f64, f64)>,
    /// The committed policy on recorded frames and, with the simulator, in closed loop.
    pub closed_loop: Option<policy_loop::LoopReport>,
}

/// Runs the demo from the repository root `root`, printing as it goes.
pub fn run(root: &Path) -> Result<Report> {
    let mut report = Report::default();
    println!("flowactor demo: configurations, geometry core, reference parity, the policy in the loop\n");

    println!("1. configurations");
    let mut files = Vec::new();
    for sub in ["", "policy", "train"] {
        let dir = root.join("configs").join(sub);
        let mut entries: Vec<PathBuf> = std::fs::read_dir(&dir)
            .with_context(|| format!("{}: cannot list", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        entries.sort();
        files.extend(entries);
    }
    for f in &files {
        let summary = flowactor_bridge::jobs::check::check_config(f)?;
        println!("   ok  {:<32} {summary}", f.strip_prefix(root).unwrap_or(f).display());
    }
    report.configs_checked = files.len();

    println!("\n2. synthetic scene through the geometry core (camera `top` of configs/aloha-sim.toml)");
    let robot: RobotConfig = load(root.join("configs/aloha-sim.toml"))?;
    let cam_cfg = robot.cameras.iter().find(|c| c.name == "top").context("aloha-sim.toml has no `top` camera")?;
    let (w, h) = (cam_cfg.width as usize, cam_cfg.height as usize);
    let e = cam_cfg.camera_to_mount.matrix();
    let camera = cam_cfg.pinhole(&e)?;
    let cube = Vector3::new(0.1, 0.5, CUBE_HALF);
    let (mut depth, truth) = render(&cam_cfg.k().cast::<f64>(), &e, w, h, &cube);
    // Sensor-like holes: a dead column and a scatter of NaN.
    for v in 0..h {
        depth[v * w + 17] = 0.0;
    }
    for i in (0..w * h).step_by(997) {
        depth[i] = f32::NAN;
    }
    let range = DepthRange::new(cam_cfg.depth.near as f32, cam_cfg.depth.far as f32)?;
    let mut points = vec![0.0f32; 3 * w * h];
    let stats = unproject(&camera, DepthImage::F32Metres(&depth), range, InvalidDepth::FarPlane, &mut points)?;
    if points.iter().any(|x| !x.is_finite()) {
        bail!("unprojection produced a non-finite point");
    }
    let mut max_err = 0.0f64;
    for (i, t) in truth.iter().enumerate() {
        if depth[i].is_finite() && depth[i] > 0.0 {
            let p = Vector3::new(points[i], points[w * h + i], points[2 * w * h + i]).cast::<f64>();
            max_err = max_err.max((p - t).norm());
        }
    }
    report.synthetic_max_error_m = max_err;
    report.synthetic_invalid_pixels = stats.invalid;
    println!(
        "   unprojected {w}x{h} depth: {} valid, {} invalid pixels (placed on the far plane); max error {:.4} mm",
        stats.valid,
        stats.invalid,
        max_err * 1e3
    );
    if max_err > 1e-4 {
        bail!("unprojection is {max_err} m off the ray-cast truth");
    }

    let (rows, cols) = token_grid(h, w, 8)?;
    let mut tokens = vec![0.0f32; 3 * rows * cols];
    lift_point_map(&points, h, w, 8, &mut tokens)?;
    report.tokens = rows * cols;
    report.cube_tokens = tokens.chunks_exact(3).filter(|p| f64::from(p[2]) > 1.5 * CUBE_HALF).count();
    let ws =
        Workspace::new(robot.safety.workspace_min.map(|x| x as f32), robot.safety.workspace_max.map(|x| x as f32))?;
    let mut normalised = tokens.clone();
    ws.normalize_in_place(&mut normalised)?;
    let inside = normalised.chunks_exact(3).filter(|p| p.iter().all(|x| (-1.0..=1.0).contains(x))).count();
    println!(
        "   lifted to {rows}x{cols} = {} scene-token positions; {} on the cube top, {inside} inside the safety workspace",
        report.tokens, report.cube_tokens
    );
    if report.cube_tokens == 0 {
        bail!("no token landed on the cube");
    }

    let runs = 200;
    let mut t_unproject = Vec::with_capacity(runs);
    let mut t_lift = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = Instant::now();
        unproject(&camera, DepthImage::F32Metres(&depth), range, InvalidDepth::FarPlane, &mut points)?;
        let t1 = Instant::now();
        lift_point_map(&points, h, w, 8, &mut tokens)?;
        t_unproject.push((t1 - t0).as_secs_f64() * 1e6);
        t_lift.push(t1.elapsed().as_secs_f64() * 1e6);
    }
    report.unproject_median_us = flowactor_runtime::stats::quantile(&t_unproject, 0.5);
    report.lift_median_us = flowactor_runtime::stats::quantile(&t_lift, 0.5);
    println!(
        "   per camera frame ({runs} runs): unproject median {:.0} us, lift median {:.0} us",
        report.unproject_median_us, report.lift_median_us
    );

    println!("\n3. parity with the official 3DFA implementation");
    match reference_case(root) {
        Some(path) => {
            let (e_pcd, e_xyz) = reference_parity(&path)?;
            println!("   {}: unprojection rel. L2 error {e_pcd:.2e}, lifting {e_xyz:.2e} (bound 1e-5)", path.display());
            if e_pcd > 1e-5 || e_xyz > 1e-5 {
                bail!("reference parity failed");
            }
            report.reference = Some((e_pcd, e_xyz));
        }
        None => println!("   reference case not found (set FLOWACTOR_SHARED to the shared/ folder): skipped"),
    }
    report.closed_loop = Some(policy_loop::run(root)?);
    println!("\nall checks passed");
    Ok(report)
}

/// Ray-casts a table top (z = 0) with a cube resting on it. Returns the depth image (along the
/// optical axis) and the world point of every pixel.
fn render(
    k: &Matrix3<f64>,
    e: &Matrix4<f64>,
    w: usize,
    h: usize,
    cube: &Vector3<f64>,
) -> (Vec<f32>, Vec<Vector3<f64>>) {
    let r = e.fixed_view::<3, 3>(0, 0).into_owned();
    let c = Vector3::new(e[(0, 3)], e[(1, 3)], e[(2, 3)]);
    let (fx, fy, cx, cy) = (k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]);
    let mut depth = vec![0.0f32; w * h];
    let mut truth = vec![Vector3::zeros(); w * h];
    for v in 0..h {
        for u in 0..w {
            // Ray with unit optical-axis component: its parameter is the depth.
            let ray = r * Vector3::new((u as f64 - cx) / fx, (v as f64 - cy) / fy, 1.0);
            let mut t = if ray.z < 0.0 { -c.z / ray.z } else { f64::INFINITY };
            // Slab test against the cube.
            let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
            for a in 0..3 {
                let lo = cube[a] - CUBE_HALF;
                let hi = cube[a] + CUBE_HALF;
                if ray[a].abs() < 1e-12 {
                    if c[a] < lo || c[a] > hi {
                        t0 = f64::INFINITY;
                    }
                } else {
                    let (a0, a1) = ((lo - c[a]) / ray[a], (hi - c[a]) / ray[a]);
                    t0 = t0.max(a0.min(a1));
                    t1 = t1.min(a0.max(a1));
                }
            }
            if t0 <= t1 && t0 < t {
                t = t0;
            }
            depth[v * w + u] = t as f32;
            truth[v * w + u] = c + ray * t;
        }
    }
    (depth, truth)
}

fn reference_case(root: &Path) -> Option<PathBuf> {
    flowactor_runtime::reference_cases::case(root, "cam1-keypose").map(|d| d.join("case.safetensors"))
}

fn reference_parity(path: &Path) -> Result<(f64, f64)> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not safetensors", path.display()))?;
    let get = |name: &str| -> Result<Vec<f32>> {
        let t = st.tensor(name).with_context(|| format!("{}: no tensor {name}", path.display()))?;
        Ok(t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
    };
    let depth = get("input.depth")?;
    let k = Matrix3::from_row_slice(&get("input.intrinsics")?);
    let e = Matrix4::from_row_slice(&get("input.extrinsics")?);
    let pcd = get("input.pcd")?;
    let xyz = get("encoder.scene_xyz")?;
    let (h, w) = (256, 256);
    let camera = flowactor_runtime::geometry::PinholeCamera::new(w, h, &k, &e)?;
    let mut points = vec![0.0f32; 3 * w * h];
    unproject(
        &camera,
        DepthImage::F32Metres(&depth),
        DepthRange::new(0.0, 100.0)?,
        InvalidDepth::CameraOrigin,
        &mut points,
    )?;
    let mut tokens = vec![0.0f32; xyz.len()];
    lift_point_map(&pcd, h, w, 8, &mut tokens)?;
    Ok((rel_l2(&points, &pcd), rel_l2(&tokens, &xyz)))
}

fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| f64::from(*y).powi(2)).sum();
    (num / den).sqrt()
}
