//! What a run leaves next to its checkpoints: `log.csv` (one row per step, validation columns
//! filled on validation steps) and `loss.png` (training and validation loss against step).
//!
//! The plot labels need a TrueType font; plotters is built without system font discovery, so a
//! DejaVu Sans file is looked up in the usual places and, when none is there, the curve is drawn
//! without text. Logging never changes what training computes.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use super::TrainError;

pub(crate) const HEADER: &str =
    "step,loss,loss_pos,loss_rot,loss_open,lr,grad_norm,samples_per_s,val_loss,val_pos_acc_1cm,data_ms";

/// One CSV row.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Record {
    pub step: usize,
    pub loss: f32,
    pub loss_pos: f32,
    pub loss_rot: f32,
    pub loss_open: f32,
    pub lr: f64,
    pub grad_norm: f32,
    pub samples_per_s: f64,
    pub val_loss: Option<f32>,
    pub val_pos_acc_1cm: Option<f32>,
    /// Time the step spent reading samples and forming the batch (the rest is the model): when
    /// it nears the step time, training is bound by reading.
    pub data_ms: f64,
}

impl Record {
    fn line(&self) -> String {
        let opt = |v: Option<f32>| v.map_or(String::new(), |x| x.to_string());
        format!(
            "{},{},{},{},{},{},{},{:.2},{},{},{:.1}",
            self.step,
            self.loss,
            self.loss_pos,
            self.loss_rot,
            self.loss_open,
            self.lr,
            self.grad_norm,
            self.samples_per_s,
            opt(self.val_loss),
            opt(self.val_pos_acc_1cm),
            self.data_ms
        )
    }

    fn parse(line: &str) -> Option<Self> {
        let f: Vec<&str> = line.split(',').collect();
        // Logs written before `data_ms` existed have ten columns.
        if f.len() != 10 && f.len() != 11 {
            return None;
        }
        let opt = |s: &str| if s.is_empty() { None } else { s.parse().ok() };
        Some(Self {
            step: f[0].parse().ok()?,
            loss: f[1].parse().ok()?,
            loss_pos: f[2].parse().ok()?,
            loss_rot: f[3].parse().ok()?,
            loss_open: f[4].parse().ok()?,
            lr: f[5].parse().ok()?,
            grad_norm: f[6].parse().ok()?,
            samples_per_s: f[7].parse().ok()?,
            val_loss: opt(f[8]),
            val_pos_acc_1cm: opt(f[9]),
            data_ms: f.get(10).and_then(|v| v.parse().ok()).unwrap_or(0.0),
        })
    }
}

/// The CSV log of a run.
#[derive(Debug)]
pub struct Log {
    path: PathBuf,
    file: std::fs::File,
    pub records: Vec<Record>,
}

fn io(path: &Path, e: std::io::Error) -> TrainError {
    TrainError::Io { path: path.to_path_buf(), source: e }
}

impl Log {
    /// Opens `dir/log.csv`, keeping the rows of steps up to `from_step` (a resumed run drops
    /// what the interrupted one logged after its last checkpoint).
    pub fn open(dir: &Path, from_step: usize) -> Result<Self, TrainError> {
        let path = dir.join("log.csv");
        let records: Vec<Record> = if from_step > 0 && path.exists() {
            let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
            text.lines().skip(1).filter_map(Record::parse).filter(|r| r.step <= from_step).collect()
        } else {
            Vec::new()
        };
        let mut file = std::fs::File::create(&path).map_err(|e| io(&path, e))?;
        writeln!(file, "{HEADER}").map_err(|e| io(&path, e))?;
        for r in &records {
            writeln!(file, "{}", r.line()).map_err(|e| io(&path, e))?;
        }
        Ok(Self { path, file, records })
    }

    pub fn push(&mut self, r: Record) -> Result<(), TrainError> {
        writeln!(self.file, "{}", r.line()).map_err(|e| io(&self.path, e))?;
        self.file.flush().map_err(|e| io(&self.path, e))?;
        self.records.push(r);
        Ok(())
    }

    /// Writes the loss curve to `path`.
    pub fn plot(&self, path: &Path) -> Result<(), TrainError> {
        plot(&self.records, path).map_err(|reason| TrainError::Plot { path: path.to_path_buf(), reason })
    }
}

/// Registers DejaVu Sans for plot labels once per process; false if the system has none.
pub fn font() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        ];
        for c in candidates {
            if let Ok(bytes) = std::fs::read(c) {
                // Registered once for the process; plotters keeps a 'static reference.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

fn plot(records: &[Record], path: &Path) -> Result<(), String> {
    use plotters::prelude::*;
    let train: Vec<(f32, f32)> =
        records.iter().filter(|r| r.loss.is_finite() && r.loss > 0.0).map(|r| (r.step as f32, r.loss)).collect();
    let val: Vec<(f32, f32)> = records
        .iter()
        .filter_map(|r| r.val_loss.filter(|v| v.is_finite() && *v > 0.0).map(|v| (r.step as f32, v)))
        .collect();
    let all = train.iter().chain(&val);
    let (lo, hi) = all.fold((f32::INFINITY, 0f32), |(lo, hi), &(_, y)| (lo.min(y), hi.max(y)));
    let (lo, hi) = if lo.is_finite() && hi > lo { (lo * 0.9, hi * 1.1) } else { (0.1, 10.0) };
    let last = records.last().map_or(1.0, |r| r.step as f32).max(1.0);
    let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let text = font();
    let mut builder = ChartBuilder::on(&root);
    builder.margin(15);
    if text {
        builder.caption("loss (log scale)", ("sans-serif", 22)).x_label_area_size(35).y_label_area_size(60);
    }
    let mut chart = builder.build_cartesian_2d(0f32..last, (lo..hi).log_scale()).map_err(|e| e.to_string())?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("step");
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(|e| e.to_string())?;
    let train_series = chart.draw_series(LineSeries::new(train, &BLUE)).map_err(|e| e.to_string())?;
    if text {
        train_series.label("training").legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    }
    let val_series =
        chart.draw_series(val.iter().map(|&(x, y)| Circle::new((x, y), 4, RED.filled()))).map_err(|e| e.to_string())?;
    if text {
        val_series.label("validation").legend(|(x, y)| Circle::new((x + 10, y), 4, RED.filled()));
        chart
            .configure_series_labels()
            .background_style(WHITE)
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}
