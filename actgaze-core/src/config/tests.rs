use super::*;

fn parse(text: &str) -> Result<ExperimentConfig> {
    let cfg = ExperimentConfig::from_toml_str(text, Path::new("test.toml"))?;
    cfg.validate()?;
    Ok(cfg)
}

fn field_of(err: &CoreError) -> &str {
    match err {
        CoreError::Config { field, .. } => field,
        other => panic!("expected a config error, got {other}"),
    }
}

fn presets_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

#[test]
fn the_defaults_validate() {
    ExperimentConfig::default()
        .validate()
        .expect("defaults are valid");
}

#[test]
fn every_preset_parses_and_validates() {
    for name in ["smoke", "quick", "paper"] {
        let path = presets_dir().join(format!("{name}.toml"));
        let cfg = ExperimentConfig::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(cfg.name, name);
    }
}

#[test]
fn the_paper_preset_uses_the_papers_settings() {
    let cfg = ExperimentConfig::load(&presets_dir().join("paper.toml")).expect("valid");
    assert_eq!(cfg.data.demos_per_task, 200);
    assert_eq!(cfg.eval.episodes, 50);
    assert_eq!((cfg.gaze.k, cfg.gaze.block, cfg.gaze.stride), (2, 2, 2));
    assert_eq!(cfg.stage1.eps_act, 0.002);
    assert_eq!(cfg.tasks, TaskName::ALL.to_vec());
}

#[test]
fn an_unknown_key_is_rejected_with_its_name() {
    let err = parse("[gaze]\nkk = 3\n").expect_err("unknown key");
    let msg = err.to_string();
    assert!(matches!(err, CoreError::ConfigParse { .. }));
    assert!(msg.contains("kk") && msg.contains("test.toml"), "{msg}");
    let err = parse("bogus = 1\n").expect_err("unknown root key");
    assert!(err.to_string().contains("bogus"), "{err}");
}

#[test]
fn an_image_side_of_60_is_rejected_naming_the_field() {
    let err = parse("[sim]\nimage_side = 60\n").expect_err("60 % 16 != 0");
    assert_eq!(field_of(&err), "sim.image_side");
    assert!(err.to_string().contains("60"), "{err}");
}

#[test]
fn k_of_100_is_rejected_naming_the_field() {
    let err = parse("[gaze]\nk = 100\n").expect_err("K > 64");
    assert_eq!(field_of(&err), "gaze.k");
    assert!(err.to_string().contains("1..=64"), "{err}");
    // With stride 1 the set holds 225 blocks, so K = 100 is fine.
    parse("[gaze]\nk = 100\nstride = 1\n").expect("K = 100 of 225");
}

#[test]
fn impossible_values_name_their_fields() {
    let cases = [
        ("[stage3]\nlambda_align = -1.0\n", "stage3.lambda_align"),
        (
            "[stage3.tasks.hose]\nlambda_align = inf\n",
            "stage3.tasks.hose.lambda_align",
        ),
        (
            "[pretrain]\nkeypoint_weight = -0.5\n",
            "pretrain.keypoint_weight",
        ),
        ("[stage1.optim]\nsteps = 0\n", "stage1.steps"),
        ("[stage2.optim]\nbatch_size = 0\n", "stage2.batch_size"),
        (
            "[policy]\nchunk = 4\nexecute_steps = 8\n",
            "policy.execute_steps",
        ),
        ("[vision]\nd_model = 30\nheads = 4\n", "vision.heads"),
        ("[data]\nval_fraction = 1.5\n", "data.val_fraction"),
        (
            "[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 2.5\nkeyed_pixels = 0.0\n",
            "sim.difficulty.keyed_pixels",
        ),
        (
            "[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = -1.0\n",
            "sim.difficulty.pixels",
        ),
        (
            concat!(
                "[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 2.5\n",
                "[sim.difficulty.tasks.lego]\ngrasp_mm = 0.0\n"
            ),
            "sim.difficulty.tasks.lego.grasp_mm",
        ),
        (
            concat!(
                "[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 2.5\n",
                "[sim.difficulty.tasks.hose]\npixels = -2.0\n"
            ),
            "sim.difficulty.tasks.hose.pixels",
        ),
        (
            // A round part has no yaw grasp tolerance.
            concat!(
                "[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 2.5\n",
                "[sim.difficulty.tasks.hose]\ngrasp_yaw_deg = 10.0\n"
            ),
            "sim.difficulty.tasks.hose.grasp_yaw_deg",
        ),
        ("[gaze]\nblock = 0\n", "gaze.block"),
        (
            "[gaze]\nrelevance_norm = { kind = \"softmax\", temperature = 0.0 }\n",
            "gaze.relevance_norm.temperature",
        ),
    ];
    for (text, field) in cases {
        let err = parse(text).expect_err(text);
        assert_eq!(field_of(&err), field, "{text}");
    }
}

#[test]
fn a_file_error_names_the_file() {
    let dir = std::env::temp_dir().join(format!("actgaze-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("bad.toml");
    std::fs::write(&path, "[sim]\nimage_side = 60\n").expect("write");
    let msg = ExperimentConfig::load(&path)
        .expect_err("invalid")
        .to_string();
    assert!(
        msg.contains("bad.toml") && msg.contains("sim.image_side"),
        "{msg}"
    );
    let missing = ExperimentConfig::load(&dir.join("missing.toml")).expect_err("missing");
    assert!(missing.to_string().contains("missing.toml"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_task_overrides_the_capture_radius_and_the_grasp_tolerance_and_bad_values_are_named() {
    let cfg = parse(concat!(
        "[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 2.5\nkeyed_pixels = 4.0\n",
        "[sim.difficulty.tasks]\nstraw = { pixels = 1.0 }\nlego = { grasp_mm = 4.0 }\n",
    ))
    .expect("valid overrides");
    let Difficulty::WristPixels { tasks, .. } = cfg.sim.difficulty else {
        panic!("wrist_pixels expected");
    };
    assert_eq!(tasks.get(TaskName::Straw).pixels, Some(1.0));
    assert_eq!(tasks.get(TaskName::Lego).grasp_mm, Some(4.0));
    assert_eq!(tasks.get(TaskName::Hose), TaskDifficulty::default());
    assert_eq!(parse(&cfg.to_toml_string()).expect("round trip"), cfg);
    // Bad values are in `impossible_values_name_their_fields`.
    let err = parse(concat!(
        "[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 2.5\n",
        "[sim.difficulty.tasks.strawberry]\npixels = 1.0\n"
    ))
    .expect_err("unknown task");
    assert!(err.to_string().contains("strawberry"), "{err}");
}

#[test]
fn an_absent_difficulty_field_takes_its_default_and_no_overrides_round_trip() {
    // A `[sim.difficulty]` table that leaves `keyed_pixels` and `tasks` out gets the defaults'
    // values, as any other absent field does.
    let partial =
        parse("[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 2.5\n").expect("valid");
    assert_eq!(partial.sim.difficulty, Difficulty::default());
    // An empty tasks table means no overrides, and it stays so through the run's config.toml.
    let none =
        parse("[sim.difficulty]\nlevel = \"wrist_pixels\"\npixels = 3.0\n[sim.difficulty.tasks]\n")
            .expect("valid");
    let Difficulty::WristPixels {
        keyed_pixels,
        tasks,
        ..
    } = none.sim.difficulty
    else {
        panic!("wrist_pixels expected");
    };
    assert_eq!(keyed_pixels, 4.0);
    assert!(tasks.is_empty());
    assert_eq!(parse(&none.to_toml_string()).expect("round trip"), none);
}

#[test]
fn a_task_overrides_lambda_align_and_an_empty_override_is_not_written() {
    let cfg = parse(
        "[stage3]\nlambda_align = 0.02\n[stage3.tasks]\nconnector = { lambda_align = 0.01 }\n",
    )
    .expect("valid override");
    assert_eq!(cfg.stage3.lambda_align(TaskName::Connector), 0.01);
    assert_eq!(cfg.stage3.lambda_align(TaskName::Straw), 0.02);
    assert_eq!(
        cfg.stage3.align_weight(TaskName::Connector, 768),
        cfg.stage3.align_weight(TaskName::Lego, 768) / 2.0
    );
    assert_eq!(parse(&cfg.to_toml_string()).expect("round trip"), cfg);
    // A config without overrides writes no `[stage3.tasks]`, so older runs' configs are unchanged.
    let plain = parse("[stage3]\nlambda_align = 0.02\n").expect("valid");
    assert!(!plain.to_toml_string().contains("stage3.tasks"));
}

#[test]
fn the_resolved_config_round_trips_through_toml() {
    let cfg = ExperimentConfig::default();
    let back = parse(&cfg.to_toml_string()).expect("round trip");
    assert_eq!(back, cfg);
}

#[test]
fn task_and_condition_names_parse() {
    assert_eq!("lego".parse::<TaskName>().ok(), Some(TaskName::Lego));
    assert!("legos".parse::<TaskName>().is_err());
    assert_eq!("glare".parse::<Condition>().ok(), Some(Condition::Glare));
}

#[test]
fn the_stem_and_the_state_embedding_default_on_and_can_be_switched_off() {
    let cfg = parse("").expect("defaults");
    assert_eq!(cfg.vision.stem, VisionStem::Conv);
    assert!(cfg.policy.state_to_actions);
    let cfg = parse("[vision]\nstem = \"linear\"\n[policy]\nstate_to_actions = false\n")
        .expect("the network of before");
    assert_eq!(cfg.vision.stem, VisionStem::Linear);
    assert!(!cfg.policy.state_to_actions);
    let err = parse("[vision]\nstem = \"resnet\"\n").expect_err("unknown stem");
    assert!(matches!(err, CoreError::ConfigParse { .. }));
    let msg = err.to_string();
    assert!(msg.contains("stem") && msg.contains("resnet"), "{msg}");
}

#[test]
fn the_position_embedding_start_is_named_and_checked() {
    let cfg = parse("[vision]\npos_embed = \"sincos\"\n").expect("sincos");
    assert_eq!(cfg.vision.pos_embed, PositionInit::Sincos);
    let cfg = parse("[vision]\npos_embed = \"random\"\n").expect("random");
    assert_eq!(cfg.vision.pos_embed, PositionInit::Random);
    let err = parse("[vision]\npos_embed = \"rope\"\n").expect_err("unknown start");
    let msg = err.to_string();
    assert!(msg.contains("pos_embed") && msg.contains("rope"), "{msg}");
}

#[test]
fn perception_pretraining_is_off_by_default_and_checked_when_on() {
    let cfg = parse("").expect("defaults");
    assert_eq!(
        cfg.pretrain.optim.steps, 0,
        "off unless a config asks for it"
    );
    let cfg = parse("[pretrain.optim]\nsteps = 40\nwarmup_steps = 2\n").expect("on");
    assert_eq!(cfg.pretrain.optim.steps, 40);
    let err = parse("[pretrain.optim]\nsteps = 5\nwarmup_steps = 10\n").expect_err("bad warmup");
    assert_eq!(field_of(&err), "pretrain.warmup_steps");
    let err = parse("[pretrain]\nsteps = 5\n").expect_err("steps belong in [pretrain.optim]");
    assert!(matches!(err, CoreError::ConfigParse { .. }), "{err}");
}

#[test]
fn the_vision_encoder_trains_in_stage1_unless_frozen() {
    assert!(!parse("").expect("defaults").stage1.freeze_vision);
    let cfg = parse("[stage1]\nfreeze_vision = true\n").expect("valid");
    assert!(cfg.stage1.freeze_vision);
    // It survives the resolved config a run directory stores.
    let again = parse(&cfg.to_toml_string()).expect("round trip");
    assert_eq!(again, cfg);
    // The frozen ViT's token cache: 4 GiB by default, 0 turns it off, a negative budget is
    // refused naming the field.
    assert_eq!(cfg.stage1.vision_cache_mib, 4096);
    let off = parse("[stage1]\nvision_cache_mib = 0\n").expect("valid");
    assert_eq!(off.stage1.vision_cache_mib, 0);
    let err = parse("[stage1]\nvision_cache_mib = -1\n").expect_err("negative");
    assert!(err.to_string().contains("vision_cache_mib"), "{err}");
}

#[test]
fn the_kernels_are_named_and_checked() {
    assert_eq!(parse("").expect("default").kernels, Kernels::Fused);
    let cfg = parse("kernels = \"decomposed\"\n").expect("decomposed");
    assert_eq!(cfg.kernels, Kernels::Decomposed);
    let err = parse("kernels = \"fast\"\n").expect_err("unknown kernels");
    assert!(matches!(err, CoreError::ConfigParse { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("kernels") && msg.contains("fast") && msg.contains("test.toml"),
        "{msg}"
    );
    assert_eq!(
        "decomposed".parse::<Kernels>().ok(),
        Some(Kernels::Decomposed)
    );
    let err = "fast".parse::<Kernels>().expect_err("unknown");
    assert!(err.to_string().contains("kernels"), "{err}");
}

#[test]
fn the_method_and_the_grounding_section_parse_and_bad_values_name_their_fields() {
    let cfg = parse("").expect("defaults");
    assert_eq!(cfg.method, Method::Actgaze);
    assert_eq!(cfg.method.grounding(), None);
    let cfg = parse(
        "method = \"cot_grounding\"\n[grounding]\nlabels = \"oracle\"\n[grounding.detector]\nmiss_rate = 0.2\n",
    )
    .expect("cot");
    assert_eq!(cfg.method.grounding(), Some(GroundingKind::Cot));
    assert_eq!(cfg.grounding.labels, BoxLabels::Oracle);
    assert_eq!(cfg.grounding.detector.miss_rate, 0.2);
    assert_eq!(
        "implicit_grounding".parse::<Method>().ok(),
        Some(Method::ImplicitGrounding)
    );
    assert!(parse("method = \"ecot\"\n").is_err());
    for (text, field) in [
        ("[grounding]\nbox_weight = -1.0\n", "grounding.box_weight"),
        ("[grounding]\ncrop_side = 0\n", "grounding.crop_side"),
        (
            "[grounding.detector]\nmiss_rate = 1.5\n",
            "grounding.detector.miss_rate",
        ),
    ] {
        let err = parse(text).expect_err(text);
        assert_eq!(field_of(&err), field, "{text}");
    }
    assert_eq!(
        parse("[reproduce]\ngrounding_tasks = [\"lego\"]\n")
            .expect("tasks")
            .reproduce
            .grounding_tasks,
        vec![TaskName::Lego]
    );
}

#[test]
fn the_lerobot_resize_mode_is_pad_by_default_stretch_on_request_and_anything_else_is_named() {
    assert_eq!(
        parse("").expect("defaults").data.lerobot.resize,
        ResizeMode::Pad
    );
    let cfg = parse("[data.lerobot]\nresize = \"stretch\"\n").expect("stretch");
    assert_eq!(cfg.data.lerobot.resize, ResizeMode::Stretch);
    let again = parse(&cfg.to_toml_string()).expect("round trip");
    assert_eq!(again, cfg);
    let cfg = parse("[data.lerobot]\nresize = \"pad\"\n").expect("pad");
    assert_eq!(cfg.data.lerobot.resize, ResizeMode::Pad);
    let err = parse("[data.lerobot]\nresize = \"crop\"\n").expect_err("no crop mode");
    assert!(matches!(err, CoreError::ConfigParse { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("resize") && msg.contains("crop") && msg.contains("test.toml"),
        "{msg}"
    );
}
