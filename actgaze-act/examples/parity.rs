//! Parity with LeRobot 0.4.4: loads a checkpoint that LeRobot itself trained and wrote
//! (`MODEL_DIR`, a `pretrained_model/`) and LeRobot's predictions on it (`CHUNKS_FILE`, written by
//! `bench/lerobot_act_peer.py predict`), runs the raw inputs LeRobot used, and prints the largest
//! absolute and relative differences to LeRobot's chunks and intermediates. Fails when the
//! unnormalized chunks differ by more than [`TOLERANCE`] relative to their largest magnitude, or
//! when the checkpoint written back differs from LeRobot's.
//!
//! `cargo run --release -p actgaze-act --example parity -- MODEL_DIR CHUNKS_FILE [KEEP_DIR]`:
//! with `KEEP_DIR`, the checkpoint this crate writes back is kept there (for LeRobot to load,
//! `bench/lerobot_act_peer.sh` does).

use std::path::Path;

use actgaze_act::ActPolicy;
use actgaze_act::weights::read_safetensors;
use burn::tensor::{Device, Tensor, TensorData};
use safetensors::SafeTensors;

type Fail = Box<dyn std::error::Error>;

/// The largest difference of the unnormalized chunks accepted, relative to LeRobot's largest
/// magnitude (measured 2026-12-24: 4.3e-6, and 2.6e-6 with random backbone batch norms).
const TOLERANCE: f32 = 1e-4;

fn get<const D: usize>(st: &SafeTensors, key: &str, device: &Device) -> Result<Tensor<D>, Fail> {
    let view = st.tensor(key).map_err(|e| format!("{key}: {e}"))?;
    let data: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let shape: [usize; D] = view
        .shape()
        .to_vec()
        .try_into()
        .map_err(|_| format!("{key}: not of rank {D}"))?;
    Ok(Tensor::from_data(TensorData::new(data, shape), device))
}

/// Prints max |a - b| and max |a - b| / max |b|, and returns the latter.
fn diff<const D: usize>(what: &str, ours: Tensor<D>, theirs: Tensor<D>) -> Result<f32, Fail> {
    if ours.dims() != theirs.dims() {
        return Err(format!("{what}: {:?} vs {:?}", ours.dims(), theirs.dims()).into());
    }
    let a: Vec<f32> = ours
        .into_data()
        .try_into_vec()
        .map_err(|e| format!("{e:?}"))?;
    let b: Vec<f32> = theirs
        .into_data()
        .try_into_vec()
        .map_err(|e| format!("{e:?}"))?;
    let max_abs = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let scale = b.iter().map(|y| y.abs()).fold(0f32, f32::max);
    let relative = max_abs / scale.max(f32::MIN_POSITIVE);
    println!(
        "{what:<48} max abs diff {max_abs:.3e}   relative to max |LeRobot| {relative:.3e}   (max |LeRobot| {scale:.3e})"
    );
    Ok(relative)
}

fn main() -> Result<(), Fail> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(model_dir), Some(chunks)) = (args.get(1), args.get(2)) else {
        return Err("usage: parity MODEL_DIR CHUNKS_FILE [KEEP_DIR]".into());
    };
    let device = Device::flex();
    let policy = ActPolicy::load(Path::new(model_dir), &device)?;
    let bytes = std::fs::read(chunks)?;
    let st = SafeTensors::deserialize(&bytes)?;
    let cams = policy.config.cameras();
    println!(
        "{model_dir}: cameras in order {:?}",
        cams.iter().map(|c| &c.0).collect::<Vec<_>>()
    );
    let images: Vec<Tensor<4>> = cams
        .iter()
        .map(|(name, _)| get::<4>(&st, name, &device))
        .collect::<Result<_, _>>()?;
    let state = match policy.config.state() {
        Some((name, _)) => Some(get::<2>(&st, &name, &device)?),
        None => None,
    };
    let chunk = policy.predict_action_chunk(&images, state.clone(), None)?;
    let worst = diff(
        "chunk (unnormalized)",
        chunk,
        get::<3>(&st, "chunk", &device)?,
    )?;
    let (n_images, n_state, _) = policy.normalize_inputs(&images, state, None)?;
    for ((name, _), img) in cams.iter().zip(&n_images) {
        let key = format!("normalized.{name}");
        diff(&key, img.clone(), get::<4>(&st, &key, &device)?)?;
    }
    if let (Some(s), Some((name, _))) = (&n_state, policy.config.state()) {
        let key = format!("normalized.{name}");
        diff(&key, s.clone(), get::<2>(&st, &key, &device)?)?;
    }
    let trace = policy.forward_normalized(&n_images, n_state, None)?;
    for ((name, _), map) in cams.iter().zip(&trace.backbone) {
        let key = format!("intermediate.backbone.{name}");
        diff(&key, map.clone(), get::<4>(&st, &key, &device)?)?;
    }
    let seq_first = |t: Tensor<3>| t.swap_dims(0, 1);
    diff(
        "intermediate.encoder_in_tokens",
        seq_first(trace.encoder_in_tokens),
        get::<3>(&st, "intermediate.encoder_in_tokens", &device)?,
    )?;
    diff(
        "intermediate.encoder_in_pos_embed",
        trace.encoder_in_pos_embed.unsqueeze_dim::<3>(1),
        get::<3>(&st, "intermediate.encoder_in_pos_embed", &device)?,
    )?;
    diff(
        "intermediate.encoder_out",
        seq_first(trace.encoder_out),
        get::<3>(&st, "intermediate.encoder_out", &device)?,
    )?;
    diff(
        "intermediate.decoder_out",
        seq_first(trace.decoder_out),
        get::<3>(&st, "intermediate.decoder_out", &device)?,
    )?;
    diff(
        "chunk.normalized",
        trace.actions,
        get::<3>(&st, "chunk.normalized", &device)?,
    )?;
    println!("unnormalized chunks: relative difference {worst:.3e} (tolerance {TOLERANCE:.0e})");
    resave(&policy, Path::new(model_dir), args.get(3).map(Path::new))?;
    if worst > TOLERANCE {
        return Err(
            format!("the chunks differ from LeRobot's by {worst:.3e} > {TOLERANCE:.0e}").into(),
        );
    }
    Ok(())
}

/// Writes the loaded policy back and checks that every tensor of LeRobot's `model.safetensors`
/// comes back with the same key, shape and bits.
fn resave(policy: &ActPolicy, model_dir: &Path, keep: Option<&Path>) -> Result<(), Fail> {
    let out = keep.map_or_else(
        || std::env::temp_dir().join(format!("actgaze-act-parity-{}", std::process::id())),
        Path::to_path_buf,
    );
    policy.save(&out)?;
    let theirs = read_safetensors(&model_dir.join("model.safetensors"))?;
    let ours = read_safetensors(&out.join("model.safetensors"))?;
    let same = theirs.len() == ours.len()
        && theirs.iter().all(|(k, t)| {
            ours.get(k).is_some_and(|o| {
                o.shape == t.shape
                    && o.data
                        .iter()
                        .map(|v| v.to_bits())
                        .eq(t.data.iter().map(|v| v.to_bits()))
            })
        });
    let reloaded = ActPolicy::load(&out, &Device::flex())?;
    match keep {
        Some(dir) => println!("re-saved checkpoint kept in {}", dir.display()),
        None => std::fs::remove_dir_all(&out)?,
    }
    println!(
        "re-saved: {} tensors, identical to LeRobot's (keys, shapes, bits): {same}; \
         reloads with the same normalizers: {}",
        ours.len(),
        reloaded.normalizer == policy.normalizer && reloaded.unnormalizer == policy.unnormalizer
    );
    if !same {
        return Err("the re-saved state dict differs from LeRobot's".into());
    }
    Ok(())
}
