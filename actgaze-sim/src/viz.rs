//! Looking at the benchmark: PNGs of the three views, copies with the ground-truth boxes drawn,
//! and a contact sheet of one expert episode (rows: frames across the phases; columns: the three
//! views with boxes; a coloured bar on the left gives the phase).

use std::path::{Path, PathBuf};

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, PixelBox, TaskName};

use crate::demonstrator::Expert;
use crate::episode::{Episode, Frame};
use crate::error::Result;
use crate::observation::{CAMERA_NAMES, Phase, VIEWS};

/// An RGB image, interleaved `[height, width, 3]` bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `[height, width, 3]` bytes.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A black image.
    pub fn new(width: usize, height: usize) -> Self {
        RgbImage {
            width,
            height,
            data: vec![0; width * height * 3],
        }
    }

    /// View `view` of a channel-first `[views, 3, side, side]` buffer.
    pub fn from_view(rgb: &[u8], side: usize, view: usize) -> Self {
        let plane = side * side;
        let v = &rgb[view * 3 * plane..(view + 1) * 3 * plane];
        let mut data = Vec::with_capacity(3 * plane);
        for i in 0..plane {
            data.extend_from_slice(&[v[i], v[plane + i], v[2 * plane + i]]);
        }
        RgbImage {
            width: side,
            height: side,
            data,
        }
    }

    fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = (y * self.width + x) * 3;
            self.data[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Draws the outline of `b` (pixel coordinates) in colour `c`.
    pub fn draw_box(&mut self, b: &PixelBox, c: [u8; 3]) {
        let x0 = b.x0.floor().max(0.0) as usize;
        let y0 = b.y0.floor().max(0.0) as usize;
        let x1 = (b.x1.ceil() as usize).saturating_sub(1).min(self.width - 1);
        let y1 = (b.y1.ceil() as usize)
            .saturating_sub(1)
            .min(self.height - 1);
        for x in x0..=x1 {
            self.put(x, y0, c);
            self.put(x, y1, c);
        }
        for y in y0..=y1 {
            self.put(x0, y, c);
            self.put(x1, y, c);
        }
    }

    /// The image scaled up by an integer `factor` (nearest neighbour).
    pub fn upscale(&self, factor: usize) -> Self {
        let mut out = RgbImage::new(self.width * factor, self.height * factor);
        for y in 0..out.height {
            for x in 0..out.width {
                let i = ((y / factor) * self.width + x / factor) * 3;
                let o = (y * out.width + x) * 3;
                out.data[o..o + 3].copy_from_slice(&self.data[i..i + 3]);
            }
        }
        out
    }

    /// Copies `src` into this image with its top-left corner at `(x, y)`.
    pub fn blit(&mut self, src: &RgbImage, x: usize, y: usize) {
        for sy in 0..src.height {
            for sx in 0..src.width {
                let i = (sy * src.width + sx) * 3;
                self.put(
                    x + sx,
                    y + sy,
                    [src.data[i], src.data[i + 1], src.data[i + 2]],
                );
            }
        }
    }

    /// Encodes the image as PNG and writes it atomically.
    ///
    /// # Errors
    /// [`crate::SimError::Core`] (PNG encoding or I/O) naming the file.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        actgaze_core::run::write_png(path, &self.data, self.width, self.height)?;
        Ok(())
    }
}

/// Colour of the boxes drawn for each phase (grasp region green, target magenta, tip cyan).
const BOX_COLOUR: [u8; 3] = [40, 255, 60];
const TARGET_COLOUR: [u8; 3] = [255, 40, 220];

/// Phase colours of the contact sheet's left bar.
fn phase_colour(p: Phase) -> [u8; 3] {
    match p {
        Phase::Approach => [80, 80, 255],
        Phase::Grasp => [0, 200, 255],
        Phase::Lift => [0, 220, 120],
        Phase::Transport => [240, 220, 0],
        Phase::Align => [255, 130, 0],
        Phase::Insert => [255, 0, 60],
    }
}

/// View `v` of `frame` with its ground-truth boxes drawn.
pub fn view_with_boxes(frame: &Frame, side: usize, v: usize) -> RgbImage {
    let mut img = RgbImage::from_view(&frame.rgb, side, v);
    let colour = if frame.phase.is_acquiring() {
        BOX_COLOUR
    } else {
        TARGET_COLOUR
    };
    for b in &frame.gt_boxes[v] {
        img.draw_box(b, colour);
    }
    img
}

/// Runs one expert episode of `task` under `condition` and returns its frames (one per step,
/// the last after the final step).
pub fn expert_frames(
    task: TaskName,
    condition: Condition,
    seed: u64,
    cfg: &SimConfig,
) -> (Vec<Frame>, Episode) {
    let mut ep = Episode::new(task, condition, seed, cfg);
    let mut expert = Expert::new(seed, cfg);
    let mut frames = vec![ep.frame()];
    while !ep.done() {
        let a = expert.act(&ep);
        ep.step(&a.executed);
        frames.push(ep.frame());
    }
    (frames, ep)
}

/// Writes, into `out_dir`, for one expert episode of `task` under `condition`:
/// `{task}_{condition}_s{seed}_{view}.png` (the three views at the first aligning frame),
/// `..._{view}_gt.png` (the same with ground-truth boxes), and `..._sheet.png`, a contact sheet of
/// up to 10 frames spread across the phases, all three views with boxes, upscaled to at least
/// 128 pixels. Returns the paths written.
///
/// # Errors
/// [`crate::SimError::Core`] for an invalid config or a PNG that cannot be written,
/// [`crate::SimError::Io`] for a directory that cannot be made, naming the file.
pub fn write_render(
    task: TaskName,
    condition: Condition,
    seed: u64,
    out_dir: &Path,
    cfg: &SimConfig,
) -> Result<Vec<PathBuf>> {
    cfg.validate()?;
    actgaze_core::io::create_dir_all(out_dir)?;
    let side = cfg.image_side;
    let (frames, _) = expert_frames(task, condition, seed, cfg);
    let stem = format!("{task}_{condition}_s{seed}");
    let mut written = Vec::new();
    let key = frames
        .iter()
        .position(|f| f.phase == Phase::Align)
        .unwrap_or(frames.len() / 2);
    for (v, name) in CAMERA_NAMES.iter().enumerate() {
        let p = out_dir.join(format!("{stem}_{name}.png"));
        RgbImage::from_view(&frames[key].rgb, side, v).write_png(&p)?;
        written.push(p);
        let p = out_dir.join(format!("{stem}_{name}_gt.png"));
        view_with_boxes(&frames[key], side, v).write_png(&p)?;
        written.push(p);
    }
    let picks = sheet_frames(&frames, 10);
    let scale = (128 / side).max(1);
    let cell = side * scale;
    let (bar, gap) = (8, 2);
    let mut sheet = RgbImage::new(bar + VIEWS * (cell + gap), picks.len() * (cell + gap));
    for (row, &t) in picks.iter().enumerate() {
        let y = row * (cell + gap);
        let c = phase_colour(frames[t].phase);
        for yy in y..y + cell {
            for xx in 0..bar - 2 {
                sheet.put(xx, yy, c);
            }
        }
        for v in 0..VIEWS {
            sheet.blit(
                &view_with_boxes(&frames[t], side, v).upscale(scale),
                bar + v * (cell + gap),
                y,
            );
        }
    }
    let p = out_dir.join(format!("{stem}_sheet.png"));
    sheet.write_png(&p)?;
    written.push(p);
    Ok(written)
}

/// Up to `n` frame indices: the first frame of every phase, then evenly spaced fill-ins.
fn sheet_frames(frames: &[Frame], n: usize) -> Vec<usize> {
    let mut picks: Vec<usize> = Vec::new();
    for (t, f) in frames.iter().enumerate() {
        if t == 0 || f.phase != frames[t - 1].phase {
            picks.push(t);
        }
    }
    picks.push(frames.len() - 1);
    let mut k = 1;
    while picks.len() < n && k < frames.len() {
        let t = k * frames.len() / n;
        if !picks.contains(&t) {
            picks.push(t);
        }
        k += 1;
    }
    picks.sort_unstable();
    picks.dedup();
    picks.truncate(n.max(1));
    picks
}
