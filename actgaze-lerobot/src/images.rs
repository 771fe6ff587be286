//! Camera features of dtype `image`: each frame's PNG or JPEG bytes in the data file's struct
//! column `{bytes, path}` (what LeRobot writes with `use_videos=False`), decoded and resized
//! to the model's side as a [`Placement`] says, as [`crate::video`] does for video frames.
//! Decoding is pure Rust (the `image` crate), so that these datasets read without FFmpeg.

use std::path::Path;

use image::imageops::FilterType;

use crate::error::{LeRobotError, Result};
use crate::video::{Placement, ResizeMode};

/// One decoded frame: `[3, side, side]` channel-first RGB bytes, and where the source frame
/// lies in it.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// `[3, side, side]` RGB bytes, black where a padded frame does not reach.
    pub chw: Vec<u8>,
    /// The source frame's size and place in the output.
    pub placement: Placement,
}

/// Decodes one frame's encoded bytes (PNG or JPEG) and resizes it to `side x side` under
/// `mode` (bicubic when growing, a triangle filter when shrinking). `path`, `key` and `row`
/// name the frame in the error.
///
/// # Errors
/// [`LeRobotError::Field`] naming the data file, the feature and the row for bytes that are
/// no image the decoder knows.
pub fn decode_frame(
    bytes: &[u8],
    side: usize,
    mode: ResizeMode,
    (path, key, row): (&Path, &str, usize),
) -> Result<Frame> {
    let rgb = image::load_from_memory(bytes)
        .map_err(|e| LeRobotError::field(path, key, format!("row {row}: not a PNG or JPEG: {e}")))?
        .to_rgb8();
    let placement = Placement::new(rgb.dimensions(), side, mode);
    let (rw, rh) = placement.resized;
    let growing = rw * rh > (rgb.width() * rgb.height()) as usize;
    let filter = if growing {
        FilterType::CatmullRom
    } else {
        FilterType::Triangle
    };
    let scaled = if (rw as u32, rh as u32) == rgb.dimensions() {
        rgb
    } else {
        image::imageops::resize(&rgb, rw as u32, rh as u32, filter)
    };
    let plane = side * side;
    let mut chw = vec![0u8; 3 * plane];
    let (ox, oy) = placement.offset;
    for (x, y, px) in scaled.enumerate_pixels() {
        let p = (y as usize + oy) * side + x as usize + ox;
        for c in 0..3 {
            chw[c * plane + p] = px.0[c];
        }
    }
    Ok(Frame { chw, placement })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_png_is_decoded_and_padded_into_the_square() {
        // A 4x2 frame, left half red, right half blue: padded into 4x4 it sits in rows 1..3.
        let (w, h) = (4usize, 2usize);
        let mut rgb = Vec::new();
        for _ in 0..h {
            for x in 0..w {
                rgb.extend_from_slice(if x < 2 { &[255, 0, 0] } else { &[0, 0, 255] });
            }
        }
        let png = actgaze_core::run::encode_png(&rgb, w, h).expect("png");
        let at = (Path::new("data.parquet"), "observation.images.front", 0);
        let frame = decode_frame(&png, 4, ResizeMode::Pad, at).expect("decodes");
        assert_eq!(frame.placement.resized, (4, 2));
        assert_eq!(frame.placement.offset, (0, 1));
        let plane = 16;
        let red = |p: usize| frame.chw[p];
        let blue = |p: usize| frame.chw[2 * plane + p];
        assert_eq!((red(4), blue(4)), (255, 0), "row 1, column 0");
        assert_eq!((red(7), blue(7)), (0, 255), "row 1, column 3");
        assert_eq!((red(0), blue(0)), (0, 0), "row 0 is padding");
        assert_eq!((red(15), blue(15)), (0, 0), "row 3 is padding");
    }

    #[test]
    fn bytes_that_are_no_image_name_the_file_feature_and_row() {
        let at = (
            Path::new("data/file-000.parquet"),
            "observation.images.front",
            7,
        );
        let err = decode_frame(b"not an image", 16, ResizeMode::Pad, at).expect_err("garbage");
        let text = err.to_string();
        assert!(
            text.contains("file-000.parquet")
                && text.contains("observation.images.front")
                && text.contains("row 7"),
            "{text}"
        );
    }
}
