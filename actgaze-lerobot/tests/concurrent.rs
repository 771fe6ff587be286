//! Several threads of one process encoding AV1 at the same time, as the test harness runs the
//! dataset tests: every file is written and decodes back. libsvtav1 keeps process-global state
//! that two live encoders race on (CI died of a SIGSEGV in `tests/split.rs`), so
//! `video::encode` lets one encoder live at a time.
//!
//! Needs the `video` feature (the system's FFmpeg): `cargo test -p actgaze-lerobot --features video`.
#![cfg(feature = "video")]

use actgaze_lerobot::VideoConfig;
use actgaze_lerobot::video::{ResizeMode, decode, encode};

#[test]
fn encoders_on_many_threads_at_once_all_write_decodable_files() {
    let dir = std::env::temp_dir().join(format!("actgaze-concurrent-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (side, frames) = (64, 6);
    let cfg = VideoConfig::default();
    std::thread::scope(|scope| {
        for t in 0..6usize {
            let (dir, cfg) = (&dir, &cfg);
            scope.spawn(move || {
                for round in 0..3usize {
                    let images: Vec<Vec<u8>> = (0..frames)
                        .map(|f| vec![(t * 40 + round * 10 + f) as u8; side * side * 3])
                        .collect();
                    let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
                    let path = dir.join(format!("t{t}-r{round}.mp4"));
                    encode(&path, &refs, side, side, 10, cfg).expect("encode");
                    let back = decode(&path, side, ResizeMode::Stretch).expect("decode");
                    assert_eq!(back.times.len(), frames, "{}", path.display());
                }
            });
        }
    });
    std::fs::remove_dir_all(&dir).expect("remove the scratch directory");
}
