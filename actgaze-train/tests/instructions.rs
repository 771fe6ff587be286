//! A dataset of several instructions (a LeRobot dataset of several tasks): the vocabulary holds
//! every one, and each frame of a batch carries its own episode's instruction.

use actgaze_core::{ExperimentConfig, TaskName};
use actgaze_sim::Dataset;
use actgaze_train::data::{DemoData, FrameRef};

const OTHER: &str = "stack the blue cube on the red cube";

#[test]
fn each_frame_of_a_batch_carries_its_own_episodes_instruction() {
    let mut cfg = ExperimentConfig::default();
    cfg.sim.image_side = 32;
    let mut dataset =
        Dataset::generate(TaskName::Straw, 3, 7, &cfg.sim, cfg.data.norm).expect("generates");
    dataset.episodes[1].instruction = OTHER.into();
    let data = DemoData::new(dataset, &cfg);
    let tok = &data.tokenizer;
    for word in ["stack", "blue", "cube", "straw"] {
        assert_ne!(tok.id(word), actgaze_policy::Tokenizer::UNK, "{word}");
    }
    let frames = [
        FrameRef { episode: 0, t: 1 },
        FrameRef { episode: 1, t: 2 },
        FrameRef { episode: 2, t: 0 },
    ];
    let batch = data
        .batch(&frames, &burn::tensor::Device::flex())
        .expect("batch");
    let ids: Vec<i64> = batch
        .obs
        .language
        .ids
        .into_data()
        .convert::<i64>()
        .try_into_vec()
        .expect("integer ids");
    let straw = actgaze_sim::tasks::instruction(TaskName::Straw);
    let want: Vec<i64> = [straw, OTHER, straw]
        .iter()
        .flat_map(|s| tok.encode(s).ids)
        .collect();
    assert_ne!(tok.encode(straw).ids, tok.encode(OTHER).ids);
    assert_eq!(ids, want);
}
