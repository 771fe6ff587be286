//! Video through the system's libav (`ffmpeg-next`): encoding RGB frames as an AV1 mp4 (the
//! `libsvtav1` encoder, yuv420p, what LeRobot writes by default) and decoding every frame of a
//! file, resized to a square side ([`Placement`]: padded to keep the aspect ratio, or
//! stretched), with its presentation time.

//!
//! The codec needs the crate's `video` feature (the system's FFmpeg libraries; `cargo xtask`
//! enables it with `--features lerobot`). Without it the parquet side builds and reads, and
//! [`encode`] and [`decode`] fail with an error that says how to build with it.

#[cfg(not(feature = "video"))]
use std::path::Path;

use actgaze_core::PixelBox;
pub use actgaze_core::config::ResizeMode;

#[cfg(not(feature = "video"))]
use crate::error::{LeRobotError, Result};

#[cfg(feature = "video")]
pub use libav::{decode, encode};

/// How the writer encodes a camera stream.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoConfig {
    /// The libav encoder (`libsvtav1`: AV1, LeRobot's default codec).
    pub encoder: String,
    /// Constant rate factor (LeRobot's default is 30; lower is closer to the frames).
    pub crf: u32,
    /// Keyframe interval in frames (LeRobot writes 2, so any frame decodes quickly).
    pub gop: u32,
    /// SVT-AV1 speed preset (0 slowest .. 13 fastest).
    pub preset: u32,
}

impl Default for VideoConfig {
    fn default() -> Self {
        VideoConfig {
            encoder: "libsvtav1".into(),
            crf: 20,
            gop: 2,
            preset: 8,
        }
    }
}

/// The name `info.json` gives the codec of `encoder`.
pub fn codec_name(encoder: &str) -> &str {
    match encoder {
        "libsvtav1" | "libaom-av1" | "librav1e" => "av1",
        "libx264" => "h264",
        "libx265" => "hevc",
        other => other,
    }
}

/// Where a `width x height` source frame lands in the `side x side` frame the model sees: scaled
/// to `resized` and drawn at `offset`, the rest black.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    /// The source frame's width and height.
    pub source: (u32, u32),
    /// The output side.
    pub side: usize,
    /// The scaled frame's width and height inside the output.
    pub resized: (usize, usize),
    /// The scaled frame's top-left corner (x, y) in the output.
    pub offset: (usize, usize),
}

impl Placement {
    /// The placement of a `source` (width, height) frame in a `side x side` output under `mode`:
    /// [`ResizeMode::Stretch`] fills the output; [`ResizeMode::Pad`] is openpi's
    /// `resize_with_pad`: the longer side becomes `side`, the shorter `floor(short * side /
    /// long)` (at least 1), and the padding `side - resized` splits as `floor(pad / 2)` before
    /// and the rest after.
    pub fn new(source: (u32, u32), side: usize, mode: ResizeMode) -> Placement {
        let (w, h) = (source.0 as usize, source.1 as usize);
        let resized = match mode {
            ResizeMode::Stretch => (side, side),
            ResizeMode::Pad if w >= h => (side, (h * side / w.max(1)).max(1)),
            ResizeMode::Pad => ((w * side / h.max(1)).max(1), side),
        };
        Placement {
            source,
            side,
            resized,
            offset: ((side - resized.0) / 2, (side - resized.1) / 2),
        }
    }

    /// A box in the source frame's pixels (`x1`, `y1` exclusive) in the output's: scaled as the
    /// frame was and moved by the offset.
    pub fn map_box(&self, b: PixelBox) -> PixelBox {
        let sx = self.resized.0 as f32 / self.source.0 as f32;
        let sy = self.resized.1 as f32 / self.source.1 as f32;
        let (ox, oy) = (self.offset.0 as f32, self.offset.1 as f32);
        PixelBox {
            x0: b.x0 * sx + ox,
            y0: b.y0 * sy + oy,
            x1: b.x1 * sx + ox,
            y1: b.y1 * sy + oy,
        }
    }
}

/// Every frame of a video file, decoded and resized.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    /// Presentation time of each frame in seconds, increasing.
    pub times: Vec<f64>,
    /// Frames `[n, 3, side, side]` (channel-first) RGB bytes.
    pub frames: Vec<u8>,
    /// The side the frames were resized to.
    pub side: usize,
    /// The stream's own size, width and height.
    pub source_size: (u32, u32),
    /// Where the source frame lies in each output frame (all of it, stretched, or padded).
    pub placement: Placement,
}

impl Decoded {
    /// The frame at `time` seconds (within `tolerance`), if the video has one.
    pub fn frame_at(&self, time: f64, tolerance: f64) -> Option<&[u8]> {
        let i = self.times.partition_point(|&t| t < time - tolerance);
        let n = 3 * self.side * self.side;
        (i < self.times.len() && (self.times[i] - time).abs() <= tolerance)
            .then(|| &self.frames[i * n..(i + 1) * n])
    }
}

/// The codec, through `ffmpeg-next`.
#[cfg(feature = "video")]
mod libav {
    use std::path::Path;

    use ffmpeg::format::Pixel;
    use ffmpeg::software::scaling;
    use ffmpeg_next as ffmpeg;

    use super::{Decoded, Placement, ResizeMode, VideoConfig};
    use crate::error::{LeRobotError, Result};

    fn init(path: &Path) -> Result<()> {
        ffmpeg::init().map_err(|e| LeRobotError::video(path, format!("libav init: {e}")))?;
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Error);
        Ok(())
    }

    /// A libav failure while doing `what` to the file `path`.
    fn failed(path: &Path, what: &str, e: ffmpeg::Error) -> LeRobotError {
        LeRobotError::video(path, format!("{what}: {e}"))
    }

    /// Encodes `frames` (each `[height, width, 3]` RGB bytes, row-major) at `fps` into the mp4 file
    /// `path`; frame `i` is shown at `i / fps` seconds.
    ///
    /// # Errors
    /// [`LeRobotError::Video`] naming the file when the encoder is missing or refuses the size, or
    /// writing fails.
    pub fn encode(
        path: &Path,
        frames: &[&[u8]],
        width: usize,
        height: usize,
        fps: u32,
        cfg: &VideoConfig,
    ) -> Result<()> {
        // libsvtav1 (1.4 in Debian's FFmpeg 5.1, and later releases) keeps process-global state
        // (its CPU topology and static tables) that an encoder's start writes and its teardown
        // frees without synchronisation, so two encoders alive at once in one process can
        // crash it (SIGSEGV). One encoder at a time, from open to teardown; each uses its own
        // threads, so little is lost.
        static ONE_ENCODER: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _one = ONE_ENCODER
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        init(path)?;
        let err = |what: &str, e: ffmpeg::Error| failed(path, what, e);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| LeRobotError::io("create directory", dir, e))?;
        }
        let codec = ffmpeg::encoder::find_by_name(&cfg.encoder).ok_or_else(|| {
            LeRobotError::video(
                path,
                format!(
                    "libav has no encoder `{}` (Debian's ffmpeg 5.1 has libsvtav1)",
                    cfg.encoder
                ),
            )
        })?;
        let mut octx = ffmpeg::format::output(&path).map_err(|e| err("open output", e))?;
        let global = octx
            .format()
            .flags()
            .contains(ffmpeg::format::Flags::GLOBAL_HEADER);
        let stream_index = {
            let ost = octx.add_stream(codec).map_err(|e| err("add stream", e))?;
            ost.index()
        };
        let mut enc = open_encoder(path, codec, (width, height), fps, global, cfg)?;
        octx.stream_mut(stream_index)
            .expect("the stream was just added")
            .set_parameters(&enc);
        // The index (moov atom) first, as LeRobot writes it, so players can start at once.
        let mut mux = ffmpeg::Dictionary::new();
        mux.set("movflags", "faststart");
        octx.write_header_with(mux)
            .map_err(|e| err("write header", e))?;
        let packets = Packets {
            stream: stream_index,
            // The time base `open_encoder` gave the encoder.
            encoder_tb: ffmpeg::Rational(1, fps as i32),
            stream_tb: octx
                .stream(stream_index)
                .expect("the stream was just added")
                .time_base(),
        };
        let mut scaler = scaling::Context::get(
            Pixel::RGB24,
            width as u32,
            height as u32,
            Pixel::YUV420P,
            width as u32,
            height as u32,
            scaling::Flags::BICUBIC | scaling::Flags::ACCURATE_RND | scaling::Flags::FULL_CHR_H_INP,
        )
        .map_err(|e| err("scaler", e))?;
        let mut rgb = ffmpeg::frame::Video::new(Pixel::RGB24, width as u32, height as u32);
        for (i, frame) in frames.iter().enumerate() {
            if frame.len() != width * height * 3 {
                return Err(LeRobotError::invalid(
                    "frames",
                    format!(
                        "frame {i} has {} bytes, a {width}x{height} RGB frame has {}",
                        frame.len(),
                        width * height * 3
                    ),
                ));
            }
            let stride = rgb.stride(0);
            let data = rgb.data_mut(0);
            for y in 0..height {
                data[y * stride..y * stride + width * 3]
                    .copy_from_slice(&frame[y * width * 3..(y + 1) * width * 3]);
            }
            let mut yuv = ffmpeg::frame::Video::empty();
            scaler.run(&rgb, &mut yuv).map_err(|e| err("convert", e))?;
            yuv.set_pts(Some(i as i64));
            enc.send_frame(&yuv).map_err(|e| err("encode", e))?;
            packets.drain(&mut enc, &mut octx, path)?;
        }
        enc.send_eof().map_err(|e| err("flush encoder", e))?;
        packets.drain(&mut enc, &mut octx, path)?;
        octx.write_trailer().map_err(|e| err("write trailer", e))?;
        Ok(())
    }

    /// The encoder `codec` opened for `(width, height)` yuv420p frames at `fps` (time base
    /// `1 / fps`), with `cfg`'s keyframe interval, crf and preset, and a global header when the
    /// container wants one (`global`).
    fn open_encoder(
        path: &Path,
        codec: ffmpeg::Codec,
        (width, height): (usize, usize),
        fps: u32,
        global: bool,
        cfg: &VideoConfig,
    ) -> Result<ffmpeg::encoder::Video> {
        let mut enc = ffmpeg::codec::context::Context::new_with_codec(codec)
            .encoder()
            .video()
            .map_err(|e| failed(path, "video encoder", e))?;
        enc.set_width(width as u32);
        enc.set_height(height as u32);
        enc.set_format(Pixel::YUV420P);
        enc.set_time_base(ffmpeg::Rational(1, fps as i32));
        enc.set_frame_rate(Some(ffmpeg::Rational(fps as i32, 1)));
        enc.set_gop(cfg.gop);
        if global {
            enc.set_flags(ffmpeg::codec::Flags::GLOBAL_HEADER);
        }
        let mut opts = ffmpeg::Dictionary::new();
        opts.set("crf", &cfg.crf.to_string());
        opts.set("preset", &cfg.preset.to_string());
        enc.open_with(opts).map_err(|e| {
            failed(
                path,
                &format!("open encoder {} at {width}x{height}", cfg.encoder),
                e,
            )
        })
    }

    /// Where the encoder's packets go: the output's stream, with the encoder's time base and
    /// the stream's.
    #[derive(Debug, Clone, Copy)]
    struct Packets {
        /// The stream's index in the output.
        stream: usize,
        /// The encoder's time base (`1 / fps`), the packets' times.
        encoder_tb: ffmpeg::Rational,
        /// The stream's time base, which the muxer chose at the header.
        stream_tb: ffmpeg::Rational,
    }

    impl Packets {
        /// Writes every packet `enc` has ready into `octx` (the file `path`), its times moved
        /// to the stream's time base.
        fn drain(
            &self,
            enc: &mut ffmpeg::encoder::Video,
            octx: &mut ffmpeg::format::context::Output,
            path: &Path,
        ) -> Result<()> {
            let mut packet = ffmpeg::Packet::empty();
            while enc.receive_packet(&mut packet).is_ok() {
                packet.set_stream(self.stream);
                packet.rescale_ts(self.encoder_tb, self.stream_tb);
                packet
                    .write_interleaved(octx)
                    .map_err(|e| failed(path, "write packet", e))?;
            }
            Ok(())
        }
    }

    /// Decodes every frame of the first video stream of `path`, converted to RGB and resized to
    /// `side x side` under `mode` ([`Placement::new`]: area averaging when shrinking, bicubic
    /// when growing; black around a padded frame).
    ///
    /// # Errors
    /// [`LeRobotError::Video`] naming the file when it cannot be opened, has no video stream, or a
    /// packet does not decode.
    pub fn decode(path: &Path, side: usize, mode: ResizeMode) -> Result<Decoded> {
        init(path)?;
        let err = |what: &str, e: ffmpeg::Error| failed(path, what, e);
        let mut ictx = ffmpeg::format::input(&path).map_err(|e| err("open", e))?;
        let (index, tb, params) = {
            let stream = ictx
                .streams()
                .best(ffmpeg::media::Type::Video)
                .ok_or_else(|| LeRobotError::video(path, "no video stream"))?;
            (stream.index(), stream.time_base(), stream.parameters())
        };
        let mut dec = ffmpeg::codec::context::Context::from_parameters(params)
            .map_err(|e| err("decoder parameters", e))?
            .decoder()
            .video()
            .map_err(|e| err("open decoder", e))?;
        let source_size = (dec.width(), dec.height());
        if source_size.0 == 0 || source_size.1 == 0 {
            return Err(LeRobotError::video(
                path,
                format!("a {}x{} video stream", source_size.0, source_size.1),
            ));
        }
        let mut out = Decoded {
            times: Vec::new(),
            frames: Vec::new(),
            side,
            source_size,
            placement: Placement::new(source_size, side, mode),
        };
        let mut converter = Converter {
            path,
            secs: f64::from(tb),
            scaler: None,
        };
        for (stream, packet) in ictx.packets() {
            if stream.index() != index {
                continue;
            }
            dec.send_packet(&packet).map_err(|e| err("decode", e))?;
            converter.receive(&mut dec, &mut out)?;
        }
        dec.send_eof().map_err(|e| err("flush decoder", e))?;
        converter.receive(&mut dec, &mut out)?;
        sort_by_time(&mut out);
        Ok(out)
    }

    /// Turns the decoder's frames into the model's: RGB, scaled as the placement says, and
    /// timed in seconds.
    struct Converter<'a> {
        /// The file (named in errors).
        path: &'a Path,
        /// Seconds per tick of the stream's time base.
        secs: f64,
        /// The scaler, made for the first frame.
        scaler: Option<scaling::Context>,
    }

    impl Converter<'_> {
        /// Takes every frame `dec` has ready: checks its size against the stream's, converts
        /// and scales it, and appends it with its time to `out`.
        fn receive(&mut self, dec: &mut ffmpeg::decoder::Video, out: &mut Decoded) -> Result<()> {
            let path = self.path;
            let mut frame = ffmpeg::frame::Video::empty();
            while dec.receive_frame(&mut frame).is_ok() {
                let pts = frame
                    .timestamp()
                    .or(frame.pts())
                    .ok_or_else(|| LeRobotError::video(path, "a frame without a timestamp"))?;
                if (frame.width(), frame.height()) != out.source_size {
                    return Err(LeRobotError::video(
                        path,
                        format!(
                            "a {}x{} frame in a {}x{} stream",
                            frame.width(),
                            frame.height(),
                            out.source_size.0,
                            out.source_size.1
                        ),
                    ));
                }
                let mut rgb = ffmpeg::frame::Video::empty();
                self.scaler(&frame, out.placement.resized)?
                    .run(&frame, &mut rgb)
                    .map_err(|e| failed(path, "convert", e))?;
                draw(out, &rgb);
                out.times.push(pts as f64 * self.secs);
            }
            Ok(())
        }

        /// The scaler from frames like `frame` to RGB at `(rw, rh)`, made on the first call:
        /// bicubic when growing, area averaging when shrinking.
        fn scaler(
            &mut self,
            frame: &ffmpeg::frame::Video,
            (rw, rh): (usize, usize),
        ) -> Result<&mut scaling::Context> {
            if self.scaler.is_none() {
                let flags = if (frame.width() as usize) < rw {
                    scaling::Flags::BICUBIC
                } else {
                    scaling::Flags::AREA
                };
                self.scaler = Some(
                    scaling::Context::get(
                        frame.format(),
                        frame.width(),
                        frame.height(),
                        Pixel::RGB24,
                        rw as u32,
                        rh as u32,
                        flags | scaling::Flags::ACCURATE_RND | scaling::Flags::FULL_CHR_H_INT,
                    )
                    .map_err(|e| failed(self.path, "scaler", e))?,
                );
            }
            Ok(self.scaler.as_mut().expect("created above"))
        }
    }

    /// Appends to `out` a `[3, side, side]` frame with `rgb`, the scaled source frame, drawn at
    /// the placement's offset, black where it does not reach.
    fn draw(out: &mut Decoded, rgb: &ffmpeg::frame::Video) {
        let (rw, rh) = out.placement.resized;
        let (ox, oy) = out.placement.offset;
        let side = out.side;
        let stride = rgb.stride(0);
        let data = rgb.data(0);
        let plane = side * side;
        let base = out.frames.len();
        out.frames.resize(base + 3 * plane, 0);
        let dst = &mut out.frames[base..];
        for y in 0..rh {
            for x in 0..rw {
                for c in 0..3 {
                    dst[c * plane + (y + oy) * side + x + ox] = data[y * stride + x * 3 + c];
                }
            }
        }
    }

    /// Puts `out`'s frames in presentation order. A decoder gives them in that order already;
    /// this sorts anyway (stable, by time).
    fn sort_by_time(out: &mut Decoded) {
        if out.times.windows(2).any(|w| w[1] < w[0]) {
            let n = 3 * out.side * out.side;
            let mut order: Vec<usize> = (0..out.times.len()).collect();
            order.sort_by(|&a, &b| out.times[a].total_cmp(&out.times[b]));
            let times = order.iter().map(|&i| out.times[i]).collect();
            let frames = order
                .iter()
                .flat_map(|&i| out.frames[i * n..(i + 1) * n].iter().copied())
                .collect();
            out.times = times;
            out.frames = frames;
        }
    }
}

/// Without the `video` feature: an error naming the file and how to build with the codec.
#[cfg(not(feature = "video"))]
fn no_codec(path: &Path) -> LeRobotError {
    LeRobotError::video(
        path,
        "this build has no video codec: build with the `video` feature of actgaze-lerobot \
         (`cargo xtask-lerobot ...`, or `cargo run --release -p xtask --features lerobot -- ...`), \
         which links the system's FFmpeg libraries",
    )
}

/// Encodes `frames` into the mp4 file `path` (needs the `video` feature).
///
/// # Errors
/// Always, without the `video` feature: [`LeRobotError::Video`] naming the file.
#[cfg(not(feature = "video"))]
pub fn encode(
    path: &Path,
    _frames: &[&[u8]],
    _width: usize,
    _height: usize,
    _fps: u32,
    _cfg: &VideoConfig,
) -> Result<()> {
    Err(no_codec(path))
}

/// Decodes every frame of `path` (needs the `video` feature).
///
/// # Errors
/// Always, without the `video` feature: [`LeRobotError::Video`] naming the file.
#[cfg(not(feature = "video"))]
pub fn decode(path: &Path, _side: usize, _mode: ResizeMode) -> Result<Decoded> {
    Err(no_codec(path))
}

#[cfg(all(test, not(feature = "video")))]
mod tests {
    use super::*;

    #[test]
    fn without_the_video_feature_the_codec_fails_naming_the_file_and_the_feature() {
        let path = Path::new("videos/observation.images.head/chunk-000/file-000.mp4");
        for err in [
            decode(path, 64, ResizeMode::Pad).expect_err("no codec"),
            encode(path, &[], 64, 64, 10, &VideoConfig::default()).expect_err("no codec"),
        ] {
            let msg = err.to_string();
            assert!(
                msg.contains("file-000.mp4") && msg.contains("--features lerobot"),
                "{msg}"
            );
        }
    }
}

#[cfg(test)]
mod placement_tests {
    use super::*;

    fn b(x0: f32, y0: f32, x1: f32, y1: f32) -> PixelBox {
        PixelBox { x0, y0, x1, y1 }
    }

    #[test]
    fn pad_keeps_the_aspect_ratio_and_centres_like_openpis_resize_with_pad() {
        // A 640x480 camera at 64 px: 64x48, 8 black rows above and below.
        let p = Placement::new((640, 480), 64, ResizeMode::Pad);
        assert_eq!((p.resized, p.offset), ((64, 48), (0, 8)));
        // Portrait: the height is the longer side.
        let p = Placement::new((480, 640), 64, ResizeMode::Pad);
        assert_eq!((p.resized, p.offset), ((48, 64), (8, 0)));
        // 96x72 (LeRobot peer's cameras) at 64: 72 * 64 / 96 = 48.
        let p = Placement::new((96, 72), 64, ResizeMode::Pad);
        assert_eq!((p.resized, p.offset), ((64, 48), (0, 8)));
        // An odd padding: 100x33 at 64 is 64x21 (floor of 21.12), 43 rows of padding, 21 above.
        let p = Placement::new((100, 33), 64, ResizeMode::Pad);
        assert_eq!((p.resized, p.offset), ((64, 21), (0, 21)));
        // An extreme strip keeps at least one row.
        let p = Placement::new((1000, 1), 16, ResizeMode::Pad);
        assert_eq!((p.resized, p.offset), ((16, 1), (0, 7)));
    }

    #[test]
    fn stretch_fills_the_side_and_a_square_source_is_placed_alike_in_both_modes() {
        let p = Placement::new((640, 480), 64, ResizeMode::Stretch);
        assert_eq!((p.resized, p.offset), ((64, 64), (0, 0)));
        for (source, side) in [(64, 64), (64, 128), (96, 32), (33, 64)] {
            let pad = Placement::new((source, source), side, ResizeMode::Pad);
            let stretch = Placement::new((source, source), side, ResizeMode::Stretch);
            assert_eq!(pad, stretch, "{source} px at {side}");
            assert_eq!((pad.resized, pad.offset), ((side, side), (0, 0)));
        }
    }

    #[test]
    fn boxes_move_with_the_frame_scale_and_offset() {
        let pad = Placement::new((640, 480), 64, ResizeMode::Pad);
        // The whole source is the scaled frame's rectangle.
        assert_eq!(
            pad.map_box(b(0.0, 0.0, 640.0, 480.0)),
            b(0.0, 8.0, 64.0, 56.0)
        );
        assert_eq!(
            pad.map_box(b(320.0, 240.0, 330.0, 250.0)),
            b(32.0, 32.0, 33.0, 33.0)
        );
        let stretch = Placement::new((640, 480), 64, ResizeMode::Stretch);
        assert_eq!(
            stretch.map_box(b(0.0, 0.0, 640.0, 480.0)),
            b(0.0, 0.0, 64.0, 64.0)
        );
        assert_eq!(
            stretch.map_box(b(320.0, 240.0, 330.0, 247.5)),
            b(32.0, 32.0, 33.0, 33.0)
        );
        // Square: both modes scale by side / source and move nothing.
        for mode in [ResizeMode::Pad, ResizeMode::Stretch] {
            let p = Placement::new((64, 64), 128, mode);
            assert_eq!(p.map_box(b(1.5, 2.0, 10.0, 63.5)), b(3.0, 4.0, 20.0, 127.0));
        }
    }
}
