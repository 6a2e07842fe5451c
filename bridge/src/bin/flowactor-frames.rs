//! `flowactor-frames`: feeds synthetic RGB-D frames into the bridge's iceoryx2 frame service.
//!
//! For a camera driver author (the frame layout and service names are in docs/PROTOCOL.md),
//! and for tests and benchmarks that need a second process. Each frame's pixels are a pattern of
//! its sequence number, so a reader can check it received the right bytes.
//!
//! ```text
//! flowactor-frames --camera cam_high [--id 0] [--count 100] [--rate 30] [--depth u16|f32] [--size 256|640x480]
//! ```
//! It exits after `--count` frames (0 = until killed).

use std::process::ExitCode;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use flowactor_bridge::transport::frames::{FrameData, FramePublisher};
use flowactor_runtime::config::robot::DepthEncoding;

struct Args {
    camera: String,
    id: u32,
    count: u64,
    rate: f64,
    depth: DepthEncoding,
    width: u32,
    height: u32,
}

/// `N` (square) or `WxH`.
fn size(v: &str) -> Result<(u32, u32), String> {
    let bad = |e: std::num::ParseIntError| format!("--size `{v}`: {e} (expected N or WxH)");
    match v.split_once('x') {
        Some((w, h)) => Ok((w.parse().map_err(bad)?, h.parse().map_err(bad)?)),
        None => v.parse().map(|n| (n, n)).map_err(bad),
    }
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        camera: String::new(),
        id: 0,
        count: 100,
        rate: 30.0,
        depth: DepthEncoding::U16Millimetres,
        width: 256,
        height: 256,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--camera" => a.camera = value()?,
            "--id" => a.id = value()?.parse().map_err(|e| format!("--id: {e}"))?,
            "--count" => a.count = value()?.parse().map_err(|e| format!("--count: {e}"))?,
            "--rate" => a.rate = value()?.parse().map_err(|e| format!("--rate: {e}"))?,
            "--size" => (a.width, a.height) = size(&value()?)?,
            "--depth" => {
                a.depth = match value()?.as_str() {
                    "u16" => DepthEncoding::U16Millimetres,
                    "f32" => DepthEncoding::F32Metres,
                    other => return Err(format!("--depth: `{other}` is neither u16 nor f32")),
                }
            }
            other => return Err(format!("unknown argument `{other}`")),
        }
    }
    if a.camera.is_empty() {
        return Err("--camera is required".into());
    }
    if !(a.rate.is_finite() && a.rate > 0.0) {
        return Err("--rate must be positive".into());
    }
    Ok(a)
}

/// The pattern a reader can check: every byte is `(sequence + index) mod 251`.
pub fn pattern(sequence: u64, buf: &mut [u8]) {
    for (i, b) in buf.iter_mut().enumerate() {
        *b = ((sequence + i as u64) % 251) as u8;
    }
}

fn main() -> ExitCode {
    let args = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("flowactor-frames: {e}");
            return ExitCode::from(2);
        }
    };
    let mut publisher = match FramePublisher::create(&args.camera, args.id, args.width, args.height) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("flowactor-frames: {e}");
            return ExitCode::FAILURE;
        }
    };
    let pixels = (args.width * args.height) as usize;
    let depth_bytes = if args.depth == DepthEncoding::F32Metres { 4 } else { 2 };
    let (mut rgb, mut depth) = (vec![0u8; pixels * 3], vec![0u8; pixels * depth_bytes]);
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let start = Instant::now();
    let mut n = 0u64;
    while args.count == 0 || n < args.count {
        n += 1;
        pattern(n, &mut rgb);
        pattern(n + 7, &mut depth);
        let capture_time_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let data = FrameData {
            width: args.width,
            height: args.height,
            rgb: &rgb,
            depth: &depth,
            depth_encoding: args.depth,
            capture_time_ns,
            intrinsics: None,
        };
        if let Err(e) = publisher.publish(&data) {
            eprintln!("flowactor-frames: {e}");
            return ExitCode::FAILURE;
        }
        let next = start + period.mul_f64(n as f64);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    ExitCode::SUCCESS
}
