//! `flowactor-frames`: feeds synthetic RGB-D frames into the bridge's iceoryx2 frame service.
//!
//! For a camera driver author (the frame layout and service names are in docs/PROTOCOL.md),
//! and for tests and benchmarks that need a second process. Each frame's pixels are a pattern of
//! its sequence number, so a reader can check it received the right bytes.
//!
//! ```text
//! flowactor-frames --camera cam_high [--id 0] [--count 100] [--rate 30] [--depth u16|f32] [--size 256|640x480]
//! ```
//! It exits after `--count` frames (0 = until killed); `--help` says the rest.

use std::process::ExitCode;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use clap::{Parser, ValueEnum};
use flowactor_bridge::transport::frames::{FrameData, FramePublisher};
use flowactor_runtime::config::robot::DepthEncoding;

/// Feeds synthetic RGB-D frames into the bridge's iceoryx2 frame service of one camera.
#[derive(Debug, Parser)]
#[command(name = "flowactor-frames", version)]
struct Args {
    /// The camera whose frame service is fed (docs/PROTOCOL.md names the services).
    #[arg(long, value_parser = clap::builder::NonEmptyStringValueParser::new())]
    camera: String,
    /// The camera's index in the robot file, written into every frame's header.
    #[arg(long, default_value_t = 0)]
    id: u32,
    /// Frames to send, then exit (0: until killed).
    #[arg(long, default_value_t = 100)]
    count: u64,
    /// Frames per second.
    #[arg(long, default_value_t = 30.0, value_parser = rate)]
    rate: f64,
    /// How depth is encoded.
    #[arg(long, value_enum, default_value_t = Depth::U16)]
    depth: Depth,
    /// Frame size: `N` (square) or `WxH`.
    #[arg(long, default_value = "256", value_parser = size)]
    size: Size,
}

/// `--depth`: the spellings of [`DepthEncoding`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Depth {
    /// 16-bit millimetres.
    #[value(name = "u16")]
    U16,
    /// 32-bit float metres.
    #[value(name = "f32")]
    F32,
}

impl From<Depth> for DepthEncoding {
    fn from(d: Depth) -> Self {
        match d {
            Depth::U16 => Self::U16Millimetres,
            Depth::F32 => Self::F32Metres,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Size {
    width: u32,
    height: u32,
}

/// `N` (square) or `WxH`.
fn size(v: &str) -> Result<Size, String> {
    let bad = |e: std::num::ParseIntError| format!("`{v}`: {e} (expected N or WxH)");
    let (width, height) = match v.split_once('x') {
        Some((w, h)) => (w.parse().map_err(bad)?, h.parse().map_err(bad)?),
        None => v.parse().map(|n| (n, n)).map_err(bad)?,
    };
    Ok(Size { width, height })
}

fn rate(v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(r) if r.is_finite() && r > 0.0 => Ok(r),
        Ok(_) => Err("must be positive".into()),
        Err(e) => Err(e.to_string()),
    }
}

/// The pattern a reader can check: every byte is `(sequence + index) mod 251`.
pub fn pattern(sequence: u64, buf: &mut [u8]) {
    for (i, b) in buf.iter_mut().enumerate() {
        *b = ((sequence + i as u64) % 251) as u8;
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    let Size { width, height } = args.size;
    let depth_encoding = DepthEncoding::from(args.depth);
    let mut publisher = match FramePublisher::create(&args.camera, args.id, width, height) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("flowactor-frames: {e}");
            return ExitCode::FAILURE;
        }
    };
    let pixels = (width * height) as usize;
    let depth_bytes = if depth_encoding == DepthEncoding::F32Metres { 4 } else { 2 };
    let (mut rgb, mut depth) = (vec![0u8; pixels * 3], vec![0u8; pixels * depth_bytes]);
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let start = Instant::now();
    let mut n = 0u64;
    while args.count == 0 || n < args.count {
        n += 1;
        pattern(n, &mut rgb);
        pattern(n + 7, &mut depth);
        let capture_time_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let data =
            FrameData { width, height, rgb: &rgb, depth: &depth, depth_encoding, capture_time_ns, intrinsics: None };
        if let Err(e) = publisher.publish(&data) {
            eprintln!("flowactor-frames: {e}");
            return ExitCode::FAILURE;
        }
        let next = start + period.mul_f64(n as f64);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    ExitCode::SUCCESS
}
