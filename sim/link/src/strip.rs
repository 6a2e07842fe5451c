//! An episode as a picture: a row of camera frames evenly spaced in time, written as PNG.

use std::path::Path;

use anyhow::{Context, Result};
use flowactor_bridge::observation::ReceivedFrame;

/// Frames shown per strip.
const PANELS: usize = 8;

/// The first camera's frames of one episode, with their ticks.
#[derive(Debug, Default)]
pub(crate) struct Strip {
    frames: Vec<(u32, u32, u32, Vec<u8>)>,
}

impl Strip {
    /// Keeps camera 0's frame of tick `t`.
    pub(crate) fn offer(&mut self, t: u32, f: &ReceivedFrame) {
        if f.camera == 0 {
            self.frames.push((t, f.width, f.height, f.rgb.clone()));
        }
    }

    /// Writes up to eight frames side by side (the first and the last included); `outcome` goes
    /// into the PNG's text chunk with the ticks shown.
    pub(crate) fn write(&self, path: &Path, outcome: &str) -> Result<()> {
        let Some(&(_, w, h, _)) = self.frames.first() else { return Ok(()) };
        let n = self.frames.len().min(PANELS);
        let pick: Vec<usize> = (0..n).map(|i| if n == 1 { 0 } else { i * (self.frames.len() - 1) / (n - 1) }).collect();
        let (w, h) = (w as usize, h as usize);
        let gap = 4;
        let width = n * w + (n - 1) * gap;
        let mut img = vec![255u8; width * h * 3];
        for (p, &i) in pick.iter().enumerate() {
            let rgb = &self.frames[i].3;
            for y in 0..h {
                let dst = (y * width + p * (w + gap)) * 3;
                img[dst..dst + w * 3].copy_from_slice(&rgb[y * w * 3..(y + 1) * w * 3]);
            }
        }
        let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width as u32, h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let ticks: Vec<String> = pick.iter().map(|&i| self.frames[i].0.to_string()).collect();
        enc.add_text_chunk("Description".into(), format!("{outcome}; ticks {}", ticks.join(", ")))?;
        let mut writer = enc.write_header()?;
        writer.write_image_data(&img).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}
