//! The trainer's promises: module shapes and masks, track heads absent at inference, the loss
//! falls, checkpoints reload with identical outputs, a resumed run equals an uninterrupted
//! one, and bad input is named.

use std::path::Path;

use burn::module::Module;
use burn::tensor::{Int, Tensor, TensorData};
use trainer::config::{MixtureComponent, TrainerConfig, Variant};
use trainer::data::{Mixture, build_batch};
use trainer::model::{CondTensor, TrackHeads, Trainee};
use trainer::train::{
    BatchTensors, forward_losses, gaussian_targets, grad_norm, init_trainee, masked_cross_entropy,
    masked_soft_cross_entropy, masked_track_loss, step_gradients, train_device,
};
use trainer::{Checkpoint, Decode, Policy, Quiet, TrainError, TrainRun, synthetic, train};

fn small() -> TrainerConfig {
    let mut c = TrainerConfig::named_or_file("tiny").expect("tiny");
    c.model.image = 32;
    c.model.patch = 8;
    c.model.width = 32;
    c.model.latents = 8;
    c.model.video_frames = 6;
    c.model.history = 3;
    c.model.chunk = 2;
    c.model.track_points = 4;
    c.model.vit_layers = 1;
    c.model.policy_layers = 1;
    c.model.track_layers = 1;
    c.train.batch = 4;
    c.train.steps = 12;
    c.train.warmup = 2;
    c.train.checkpoint_every = 6;
    c.train.augment_shift = 2;
    c.train.prefetch = 2;
    c.train.lr = 1e-3;
    c
}

fn run<'a>(c: &'a TrainerConfig, variant: &'a str, set: &'a trainer::TrainSet, out: &'a Path) -> TrainRun<'a> {
    TrainRun { config: c, variant, mixture: &[], set, out_dir: out, resume: None, threads: 1 }
}

#[test]
fn every_module_has_the_documented_shapes() {
    let c = small();
    let m = &c.model;
    let set = synthetic::demos(4, m.image, 8, 1);
    let device = train_device().expect("device");
    let t = init_trainee(&c, Variant::named("gen2act").expect("variant"), &set, &device);
    let mixture = Mixture::new(&set.demos, &[]).expect("mixture");
    let batch = build_batch(&set, &mixture, m, &c.train, trainer::Conditioning::Video, 1);
    let bt = BatchTensors::new(&batch, m, trainer::Conditioning::Video, 2, &device);
    let frames = t.net.encode_frames(bt.history.clone());
    let patches = m.patches();
    assert_eq!(frames.dims(), [4, m.history, patches, m.width]);
    let cond = t.net.condition(bt.cond.clone());
    assert_eq!(cond.z.dims(), [4, m.latents, m.width]);
    assert_eq!(cond.first.as_ref().expect("video has a first frame").dims(), [4, patches, m.width]);
    let (z_r, oldest) = t.net.history(bt.history.clone());
    assert_eq!(z_r.dims(), [4, m.latents, m.width]);
    assert_eq!(oldest.dims(), [4, patches, m.width]);
    let logits = t.net.act(&cond, z_r.clone());
    assert_eq!(logits.action.dims(), [4, m.chunk, 2, 256]);
    assert_eq!(logits.gripper.dims(), [4, m.chunk, 2]);
    assert_eq!(logits.terminate.dims(), [4, m.chunk, 2]);
    let heads = t.tracks.as_ref().expect("gen2act trains track heads");
    let pg = heads.psi_g.forward(
        bt.g.0.clone(),
        Some(bt.g_times.clone()),
        cond.first.clone().expect("first"),
        cond.z.clone(),
    );
    assert_eq!(pg.dims(), [4, m.track_points, m.video_frames, 2]);
    let pr = heads.psi_r.forward(bt.r.0.clone(), None, oldest.clone(), z_r.clone());
    assert_eq!(pr.dims(), [4, m.track_points, m.history + m.chunk, 2]);
    // Query times are fixed features that vanish at the first frame: first-frame queries
    // predict what they predict without times, later ones something else.
    let first = cond.first.clone().expect("first");
    let zero = Tensor::<3>::zeros([4, m.track_points, 1], &device);
    let without = heads.psi_g.forward(bt.g.0.clone(), None, first.clone(), cond.z.clone());
    let at_zero = heads.psi_g.forward(bt.g.0.clone(), Some(zero.clone()), first.clone(), cond.z.clone());
    assert_eq!(without.to_data(), at_zero.to_data());
    let later = heads.psi_g.forward(bt.g.0.clone(), Some(zero.add_scalar(0.5)), first, cond.z.clone());
    assert_ne!(without.to_data(), later.to_data());

    // The language and goal baselines.
    let lang = init_trainee(&c, Variant::named("rt1").expect("rt1"), &set, &device);
    assert!(lang.tracks.is_none());
    let ids = Tensor::<2, Int>::from_data(TensorData::new(vec![2i64; 4 * m.text_tokens], [4, m.text_tokens]), &device);
    assert_eq!(lang.net.condition(CondTensor::Words(ids)).z.dims(), [4, m.text_tokens, m.width]);
    // Keypoints add one token a frame, after the patches'.
    let mut kc = c.clone();
    kc.model.keypoints = 6;
    let kt = init_trainee(&kc, Variant::named("gen2act").expect("variant"), &set, &device);
    assert_eq!(kt.net.encode_frames(bt.history.clone()).dims(), [4, m.history, patches + 1, m.width]);
    let goal = init_trainee(&c, Variant::named("rt1-gc").expect("rt1-gc"), &set, &device);
    let gb = build_batch(&set, &mixture, m, &c.train, trainer::Conditioning::Goal, 1);
    let gt = BatchTensors::new(&gb, m, trainer::Conditioning::Goal, 2, &device);
    assert_eq!(goal.net.condition(gt.cond).z.dims(), [4, m.latents, m.width]);
}

#[test]
fn masks_exclude_what_they_mask() {
    let device = train_device().expect("device");
    let logits = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 2.0, 1.0, -1.0, 3.0, 0.5], [3, 2]), &device);
    let targets = Tensor::<1, Int>::from_data(TensorData::new(vec![1i64, 0, 1], [3]), &device);
    let w_all = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 1.0, 0.0], [3]), &device);
    let other_target = Tensor::<1, Int>::from_data(TensorData::new(vec![1i64, 0, 0], [3]), &device);
    let a: f32 = masked_cross_entropy(logits.clone(), targets, w_all.clone()).into_scalar();
    let b: f32 = masked_cross_entropy(logits, other_target, w_all).into_scalar();
    assert_eq!(a, b, "a masked row's target must not matter");
    assert!(a > 0.0);

    let pred = Tensor::<4>::zeros([1, 2, 1, 2], &device);
    let t1 = Tensor::<4>::from_data(TensorData::new(vec![0.1f32, 0.0, 5.0, 5.0], [1, 2, 1, 2]), &device);
    let t2 = Tensor::<4>::from_data(TensorData::new(vec![0.1f32, 0.0, -9.0, 1.0], [1, 2, 1, 2]), &device);
    let vis = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 2, 1]), &device);
    let l1: f32 = masked_track_loss(pred.clone(), t1, vis.clone(), 4.0).into_scalar();
    let l2: f32 = masked_track_loss(pred, t2, vis, 4.0).into_scalar();
    assert_eq!(l1, l2, "an invisible point must not matter");
    assert!((l1 - 0.16).abs() < 1e-5, "0.1 image units at 4 patches is 0.4 patches: {l1}");
}

#[test]
fn track_heads_are_absent_at_inference_and_change_nothing() {
    let c = small();
    let set = synthetic::demos(4, c.model.image, 8, 2);
    let dir = tempfile::tempdir().expect("tmp");
    let s = train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet).expect("train");
    let full = Checkpoint::read(&s.checkpoint, true).expect("read");
    assert!(!full.tracks.is_empty(), "the checkpoint keeps the track heads for resuming");
    let policy = Policy::load(&s.checkpoint).expect("load");
    // The inference network has exactly the policy's parameters: no track heads.
    let device = train_device().expect("device");
    let fresh = init_trainee(&c, Variant::named("gen2act").expect("variant"), &set, &device);
    let heads = TrackHeads::new(&c.model, &device).num_params();
    assert_eq!(policy.num_params(), fresh.net.num_params());
    assert_eq!(fresh.num_params(), fresh.net.num_params() + heads);
    // Removing the heads from a trainee does not change the policy's output.
    let d = &set.demos[0];
    let with = Trainee { net: fresh.net.clone(), tracks: fresh.tracks.clone() };
    let without = Trainee { net: fresh.net.clone(), tracks: None };
    let mixture = Mixture::new(&set.demos, &[]).expect("mixture");
    let b = build_batch(&set, &mixture, &c.model, &c.train, trainer::Conditioning::Video, 3);
    let bt = BatchTensors::new(&b, &c.model, trainer::Conditioning::Video, 2, &device);
    let a = with.net.act(&with.net.condition(bt.cond.clone()), with.net.history(bt.history.clone()).0);
    let z = without.net.act(&without.net.condition(bt.cond.clone()), without.net.history(bt.history.clone()).0);
    assert_eq!(a.action.into_data(), z.action.into_data());
    let cond = policy.condition(&d.video, &d.instruction).expect("condition");
    let acts = policy.act(&[(&d.frames[..3], &cond)]).expect("act");
    assert_eq!(acts.len(), 1);
    assert_eq!(acts[0].len(), c.model.chunk);
}

#[test]
fn soft_action_targets_are_gaussian_and_their_loss_is_ordinal() {
    let device = train_device().expect("device");
    let bins = 32;
    let targets = |v: Vec<i64>| {
        let n = v.len();
        Tensor::<1, Int>::from_data(TensorData::new(v, [n]), &device)
    };
    let q = gaussian_targets(targets(vec![10, 0]), bins, 2.0);
    let rows: Vec<f32> = q.into_data().try_into_vec::<f32>().expect("floats");
    for (r, centre) in [(0, 10usize), (1, 0)] {
        let row = &rows[r * bins..(r + 1) * bins];
        let sum: f32 = row.iter().sum();
        assert!((sum - 1.0).abs() < 1e-5, "row {r} sums to {sum}");
        let peak = (0..bins).max_by(|&a, &b| row[a].total_cmp(&row[b])).expect("a peak");
        assert_eq!(peak, centre, "row {r} peaks at its target");
    }
    let row = &rows[..bins];
    assert!((row[8] - row[12]).abs() < 1e-6, "symmetric about the target");
    // exp(-1/(2*4)) between the target and one bin off, before normalisation.
    assert!((row[11] / row[10] - (-0.125f32).exp()).abs() < 1e-5, "{} / {}", row[11], row[10]);

    // Logits peaked at bin b: the soft loss grows with the distance of b from the target,
    // while the hard loss cannot tell a near miss from a far one.
    let w = Tensor::<1>::from_data(TensorData::new(vec![1.0f32], [1]), &device);
    let peaked = |b: usize| {
        let mut l = vec![0.0f32; bins];
        l[b] = 8.0;
        Tensor::<2>::from_data(TensorData::new(l, [1, bins]), &device)
    };
    let soft_at = |b: usize| -> f32 {
        masked_soft_cross_entropy(peaked(b), gaussian_targets(targets(vec![10]), bins, 2.0), w.clone()).into_scalar()
    };
    let hard_at = |b: usize| -> f32 { masked_cross_entropy(peaked(b), targets(vec![10]), w.clone()).into_scalar() };
    let (at, near, far) = (soft_at(10), soft_at(11), soft_at(25));
    assert!(at < near && near < far, "at {at}, one off {near}, far {far}");
    assert!((hard_at(11) - hard_at(25)).abs() < 1e-5);

    // It is a KL divergence: 0 when the prediction is the targets, the hard loss for one-hot
    // targets, and a masked row does not count.
    let q1 = gaussian_targets(targets(vec![10]), bins, 2.0);
    let zero: f32 = masked_soft_cross_entropy(q1.clone().log(), q1, w.clone()).into_scalar();
    assert!(zero.abs() < 1e-5, "{zero}");
    let logits = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 2.0, 1.0, -1.0, 3.0, 0.5], [3, 2]), &device);
    let onehot = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 1.0, 1.0, 0.0, 0.0, 1.0], [3, 2]), &device);
    let other = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 1.0, 1.0, 0.0, 1.0, 0.0], [3, 2]), &device);
    let w3 = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 1.0, 0.0], [3]), &device);
    let soft: f32 = masked_soft_cross_entropy(logits.clone(), onehot, w3.clone()).into_scalar();
    let masked: f32 = masked_soft_cross_entropy(logits.clone(), other, w3.clone()).into_scalar();
    let hard: f32 = masked_cross_entropy(logits, targets(vec![1, 0, 1]), w3).into_scalar();
    assert!((soft - hard).abs() < 1e-5 && (soft - masked).abs() < 1e-6, "{soft} {hard} {masked}");
}

#[test]
fn the_loss_falls_on_a_small_fixed_dataset() {
    let mut c = small();
    c.train.steps = 240;
    c.train.checkpoint_every = 240;
    c.train.warmup = 10;
    let set = synthetic::demos(8, c.model.image, 8, 3);
    let dir = tempfile::tempdir().expect("tmp");
    let s = train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet).expect("train");
    let mean = |xs: &[trainer::LossPoint]| xs.iter().map(|p| f64::from(p.bc)).sum::<f64>() / xs.len() as f64;
    let (first, last) = (mean(&s.history[..20]), mean(&s.history[220..]));
    eprintln!("bc loss: first 20 steps {first:.3}, last 20 steps {last:.3}");
    assert!(last < 0.85 * first, "bc loss went from {first:.3} to {last:.3}");
    let track_first = s.history[..20].iter().map(|p| f64::from(p.track)).sum::<f64>();
    let track_last = s.history[220..].iter().map(|p| f64::from(p.track)).sum::<f64>();
    assert!(track_last < track_first, "track loss went from {track_first:.3} to {track_last:.3}");

    c.train.label_sigma = 2.0;
    let dir = tempfile::tempdir().expect("tmp");
    let s = train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet).expect("train with soft targets");
    let (first, last) = (mean(&s.history[..20]), mean(&s.history[220..]));
    eprintln!("bc loss with soft targets (sigma 2 bins): first 20 steps {first:.3}, last 20 steps {last:.3}");
    assert!(last < 0.85 * first, "bc loss with soft targets went from {first:.3} to {last:.3}");
}

/// The small configuration's Gen2Act trained on 4 synthetic demos: the demos, the folder
/// holding its checkpoints, and the run's summary.
fn trained_small() -> (TrainerConfig, trainer::TrainSet, tempfile::TempDir, trainer::TrainSummary) {
    let c = small();
    let set = synthetic::demos(4, c.model.image, 8, 4);
    let dir = tempfile::tempdir().expect("tmp");
    let s = train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet).expect("train");
    (c, set, dir, s)
}

#[test]
fn a_checkpoint_reloads_with_identical_outputs() {
    let (c, set, _dir, s) = trained_small();
    let a = Policy::load(&s.checkpoint).expect("load");
    let b = Policy::load(&s.checkpoint).expect("load again");
    let d = &set.demos[1];
    let (ca, cb) = (a.condition(&d.video, "").expect("c"), b.condition(&d.video, "").expect("c"));
    let la = a.logits(&[(&d.frames[..5], &ca), (&d.frames[..2], &ca)]).expect("logits");
    let lb = b.logits(&[(&d.frames[..5], &cb), (&d.frames[..2], &cb)]).expect("logits");
    assert_eq!(la, lb);
    // Batched and one-at-a-time inference agree, to the bit.
    let one = a.logits(&[(&d.frames[..2], &ca)]).expect("one");
    assert_eq!(one, la[la.len() / 2..], "batched and single logits");
    let ck = Checkpoint::read(&s.checkpoint, false).expect("read");
    assert_eq!(ck.meta.step, c.train.steps);
}

#[test]
fn mean_decoding_weights_each_bin_by_its_probability() {
    let (_, set, _dir, s) = trained_small();
    let p = Policy::load(&s.checkpoint).expect("load");
    let d = &set.demos[2];
    let cond = p.condition(&d.video, "").expect("c");
    let env = [(&d.frames[..3], &cond)];
    let logits = p.logits(&env).expect("logits");
    let space = &p.meta().action_space;
    let (dims, bins) = (space.dims.len(), space.bins as usize);
    let mode = p.act_decoded(&env, Decode::Mode).expect("mode");
    assert_eq!(mode, p.act(&env).expect("act"), "act reads the most likely bins");
    let mean = p.act_decoded(&env, Decode::Mean).expect("mean");
    for (c, (m, a)) in mean[0].iter().zip(&mode[0]).enumerate() {
        assert_eq!((m.gripper_closed, m.terminate), (a.gripper_closed, a.terminate), "flags are read alike");
        for (k, dim) in space.dims.iter().enumerate() {
            let row = &logits[(c * dims + k) * bins..][..bins];
            let top = row.iter().copied().fold(f32::MIN, f32::max);
            let w: Vec<f64> = row.iter().map(|&l| f64::from(l - top).exp()).collect();
            let total: f64 = w.iter().sum();
            let width = (dim.high - dim.low) / bins as f64;
            let expected: f64 =
                w.iter().enumerate().map(|(t, q)| q / total * (dim.low + (t as f64 + 0.5) * width)).sum();
            assert!(
                (m.delta[k] - expected).abs() < 1e-4 * (dim.high - dim.low),
                "{}: {} against {expected}",
                dim.name,
                m.delta[k]
            );
            assert!((dim.low..=dim.high).contains(&m.delta[k]));
        }
    }
}

#[test]
fn a_resumed_run_ends_with_the_same_weights() {
    let c = small();
    let set = synthetic::demos(6, c.model.image, 8, 5);
    let whole = tempfile::tempdir().expect("tmp");
    let s = train(&run(&c, "gen2act", &set, whole.path()), &mut Quiet).expect("uninterrupted");
    assert_eq!(s.checkpoints.len(), 2);
    // The worker is lost after the first checkpoint: a new run continues from it.
    let cut = tempfile::tempdir().expect("tmp");
    let resumed_dir = tempfile::tempdir().expect("tmp");
    let mid = cut.path().join("mid.g2ackpt");
    std::fs::copy(&s.checkpoints[0], &mid).expect("copy");
    let r = train(&TrainRun { resume: Some(&mid), ..run(&c, "gen2act", &set, resumed_dir.path()) }, &mut Quiet)
        .expect("resumed");
    assert_eq!(r.resumed_from, 6);
    let a = Checkpoint::read(&s.checkpoint, true).expect("a");
    let b = Checkpoint::read(&r.checkpoint, true).expect("b");
    assert_eq!(a.meta.history, b.meta.history, "same batches, losses and learning rates");
    let pa = Policy::load(&s.checkpoint).expect("pa");
    let pb = Policy::load(&r.checkpoint).expect("pb");
    let d = &set.demos[2];
    let la = pa.logits(&[(&d.frames[..4], &pa.condition(&d.video, "").expect("c"))]).expect("la");
    let lb = pb.logits(&[(&d.frames[..4], &pb.condition(&d.video, "").expect("c"))]).expect("lb");
    let worst = la.iter().zip(&lb).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "resumed weights differ: logits up to {worst} apart");
}

#[test]
fn bad_input_is_named() {
    let c = small();
    let dir = tempfile::tempdir().expect("tmp");
    let mut set = synthetic::demos(4, c.model.image, 8, 6);
    // An empty mixture component.
    let mix = [MixtureComponent { source: "kinesthetic".into(), weight: 1.0 }];
    let e = train(&TrainRun { mixture: &mix, ..run(&c, "gen2act", &set, dir.path()) }, &mut Quiet)
        .expect_err("no such source")
        .to_string();
    assert!(e.contains("kinesthetic") && e.contains("expert"), "{e}");
    // A checkpoint of another configuration.
    let s = train(&run(&c, "rt1", &set, dir.path()), &mut Quiet).expect("train rt1");
    let mut other = c.clone();
    other.model.width = 64;
    other.name = "wider".into();
    let e = train(&TrainRun { resume: Some(&s.checkpoint), ..run(&other, "rt1", &set, dir.path()) }, &mut Quiet)
        .expect_err("other config")
        .to_string();
    assert!(e.contains("wider") && e.contains("configuration"), "{e}");
    // Not a checkpoint at all.
    let junk = dir.path().join("junk.g2ackpt");
    std::fs::write(&junk, b"hello").expect("write");
    assert!(Policy::load(&junk).expect_err("junk").to_string().contains("not a gen2act checkpoint"));
    // Wrongly sized images.
    set.demos[0].frames[0] = trainer::Image { width: 8, height: 8, rgb: vec![0; 192] };
    let e = train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet).expect_err("bad image").to_string();
    assert!(e.contains("8x8"), "{e}");
    // No demos.
    set.demos.clear();
    assert!(matches!(train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet), Err(TrainError::Data(_))));
}

#[test]
fn a_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint() {
    let mut c = small();
    c.train.lr = 1e30;
    c.train.clip_norm = 1e30;
    c.train.warmup = 1;
    c.train.steps = 40;
    c.train.checkpoint_every = 1;
    let set = synthetic::demos(4, c.model.image, 8, 7);
    let dir = tempfile::tempdir().expect("tmp");
    match train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet) {
        Err(TrainError::NotFinite { step, last_checkpoint: Some(p), .. }) => {
            assert!(step > 1);
            let ck = Checkpoint::read(&p, true).expect("the last good checkpoint reads");
            assert_eq!(ck.meta.step, step - 1);
        }
        other => panic!("expected a non-finite loss, got {other:?}"),
    }
}

#[test]
fn the_same_seed_trains_the_same_policy() {
    let c = small();
    let set = synthetic::demos(4, c.model.image, 8, 8);
    let (a, b) = (tempfile::tempdir().expect("tmp"), tempfile::tempdir().expect("tmp"));
    let sa = train(&run(&c, "gen2act", &set, a.path()), &mut Quiet).expect("a");
    let sb = train(&run(&c, "gen2act", &set, b.path()), &mut Quiet).expect("b");
    assert_eq!(sa.history, sb.history);
    let (pa, pb) = (Policy::load(&sa.checkpoint).expect("pa"), Policy::load(&sb.checkpoint).expect("pb"));
    let d = &set.demos[0];
    let la = pa.logits(&[(&d.frames[..2], &pa.condition(&d.video, "").expect("c"))]).expect("la");
    let lb = pb.logits(&[(&d.frames[..2], &pb.condition(&d.video, "").expect("c"))]).expect("lb");
    assert_eq!(la, lb);
    // Another seed, another policy.
    let mut other = c.clone();
    other.train.seed = 99;
    let so = train(&run(&other, "gen2act", &set, b.path()), &mut Quiet).expect("other");
    assert_ne!(so.history, sa.history);
}

#[test]
fn the_track_loss_is_all_that_separates_gen2act_from_gen2act_without_tracks() {
    // What makes runs of the two at one seed a paired comparison (`g2a bench follow`).
    let c = small();
    let set = synthetic::demos(4, c.model.image, 8, 5);
    let device = train_device().expect("device");
    let mixture = Mixture::new(&set.demos, &[]).expect("mixture");
    let b = build_batch(&set, &mixture, &c.model, &c.train, trainer::Conditioning::Video, 3);
    let bt = BatchTensors::new(&b, &c.model, trainer::Conditioning::Video, 2, &device);
    // Parameters are drawn when first used, so each trainee acts before the next is made,
    // as in training, where the policy's forward pass comes before the track heads'.
    let first_actions = |variant: &str| {
        let t = init_trainee(&c, Variant::named(variant).expect("variant"), &set, &device);
        let a = t.net.act(&t.net.condition(bt.cond.clone()), t.net.history(bt.history.clone()).0);
        (t.tracks.is_some(), a.action.into_data())
    };
    let (with, without) = (first_actions("gen2act"), first_actions("gen2act-notrack"));
    assert_eq!((with.0, without.0), (true, false));
    assert_eq!(with.1, without.1, "the same initial policy");
    // Trained with the track loss weighted 0, Gen2Act's behaviour-cloning loss is that of
    // Gen2Act without tracks at every step; with its weight, it is not.
    let bc = |c: &TrainerConfig, variant: &str| -> Vec<f32> {
        let dir = tempfile::tempdir().expect("tmp");
        let s = train(&run(c, variant, &set, dir.path()), &mut Quiet).expect("train");
        s.history.iter().map(|p| p.bc).collect()
    };
    let mut zero = c.clone();
    zero.train.track_weight = 0.0;
    let plain = bc(&c, "gen2act-notrack");
    assert_eq!(bc(&zero, "gen2act"), plain);
    assert_ne!(bc(&c, "gen2act"), plain);
}

/// A Gen2Act policy of the `tiny` configuration trained two steps (batch 2) on `n` synthetic
/// demos of 10 frames, and the demos.
fn tiny_policy(n: usize) -> (Policy, trainer::TrainSet) {
    tiny_policy_with(n, 0)
}

/// [`tiny_policy`] with `keypoints` spatial-softmax keypoints a frame.
fn tiny_policy_with(n: usize, keypoints: usize) -> (Policy, trainer::TrainSet) {
    let mut c = TrainerConfig::named_or_file("tiny").expect("tiny");
    c.model.keypoints = keypoints;
    c.train.steps = 2;
    c.train.checkpoint_every = 2;
    c.train.batch = 2;
    let set = synthetic::demos(n, c.model.image, 10, 5);
    let dir = tempfile::tempdir().expect("tmp");
    let s = train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet).expect("train");
    (Policy::load(&s.checkpoint).expect("load"), set)
}

#[test]
fn inference_is_bit_for_bit_repeatable_under_concurrent_load() {
    let (p, set) = tiny_policy(2);
    let d = &set.demos[0];
    let cond = p.condition(&d.video, &d.instruction).expect("condition");
    let reference = p.logits(&[(&d.frames[..8], &cond)]).expect("logits");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let busy = std::thread::spawn(move || {
        let mut x = 0u64;
        while !flag.load(std::sync::atomic::Ordering::Relaxed) {
            x = x.wrapping_add((0..200_000u64).map(|i| i.wrapping_mul(i)).sum::<u64>());
        }
        x
    });
    let mut differing = 0;
    for _ in 0..20 {
        let cond = p.condition(&d.video, &d.instruction).expect("condition");
        let l = p.logits(&[(&d.frames[..8], &cond)]).expect("logits");
        differing += usize::from(l != reference);
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = busy.join();
    assert_eq!(differing, 0, "{differing} of 20 repeated calls gave other logits");
}

/// The `tiny` configuration's shapes (64x64 frames, 16x16 patches: 768 pixels a patch), on
/// which one episode alone and the same episode among others got logits a few ulps apart
/// before the patch embedding's products were kept to [`trainer::model::MAX_DOT`] inputs.
#[test]
fn an_episode_gets_the_same_logits_alone_and_in_any_batch() {
    for keypoints in [0, 16] {
        an_episode_alone_and_in_batches(keypoints);
    }
}

fn an_episode_alone_and_in_batches(keypoints: usize) {
    let (p, set) = tiny_policy_with(9, keypoints);
    let conds: Vec<_> = set.demos.iter().map(|d| p.condition(&d.video, "").expect("condition")).collect();
    // Histories of several lengths, so that rows differ in what they repeat too.
    let envs: Vec<(&[trainer::Image], &trainer::EnvCondition)> =
        set.demos.iter().zip(&conds).enumerate().map(|(i, (d, c))| (&d.frames[..2 + i % 7], c)).collect();
    // Each call on fresh clones of the conditions, which keep no frame tokens: every frame
    // is encoded in that call's batch.
    let fresh = |envs: &[(&[trainer::Image], &trainer::EnvCondition)]| -> Vec<f32> {
        let conds: Vec<trainer::EnvCondition> = envs.iter().map(|(_, c)| (*c).clone()).collect();
        let envs: Vec<_> = envs.iter().zip(&conds).map(|((f, _), c)| (*f, c)).collect();
        p.logits(&envs).expect("logits")
    };
    let alone: Vec<Vec<f32>> = envs.iter().map(|e| fresh(&[*e])).collect();
    let n = alone[0].len();
    for b in 2..=envs.len() {
        let all = fresh(&envs[..b]);
        for (i, one) in alone.iter().enumerate().take(b) {
            let got = &all[i * n..(i + 1) * n];
            let differ = got.iter().zip(one).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
            assert_eq!(
                differ, 0,
                "{keypoints} keypoints, episode {i} in a batch of {b}: {differ} of {n} logits differ from its logits alone"
            );
        }
    }
    // In another order too.
    let reversed: Vec<_> = envs.iter().rev().copied().collect();
    let all = fresh(&reversed);
    for (j, one) in alone.iter().rev().enumerate() {
        assert!(all[j * n..(j + 1) * n].iter().zip(one).all(|(x, y)| x.to_bits() == y.to_bits()), "row {j} reversed");
    }
}

#[test]
fn episodes_encoded_once_give_the_losses_and_gradients_of_their_samples_one_by_one() {
    let mut c = small();
    c.train.batch = 6;
    c.train.episode_samples = 3;
    c.validate().expect("3 divides 6");
    let set = synthetic::demos(4, c.model.image, 8, 3);
    let device = train_device().expect("device");
    let mixture = Mixture::new(&set.demos, &[]).expect("mixture");
    let dims = set.action_space.dims.len();
    for variant in ["gen2act", "rt1", "rt1-gc"] {
        let v = Variant::named(variant).expect("variant");
        let trainee = init_trainee(&c, v, &set, &device);
        let grouped = build_batch(&set, &mixture, &c.model, &c.train, v.conditioning, 3);
        assert_eq!((grouped.size, grouped.group), (6, 3));
        let one_by_one = grouped.ungrouped(c.model.history);
        let losses = |b: &trainer::data::Batch| {
            let bt = BatchTensors::new(b, &c.model, v.conditioning, dims, &device);
            let l = forward_losses(&trainee, &bt, &c.model, &c.train);
            let scalar = |t: Tensor<1>| f64::from(t.into_scalar::<f32>());
            let total = scalar(l.total.clone());
            let grads = burn::optim::GradientsParams::from_grads(l.total.backward(), &trainee);
            (total, scalar(l.bc), l.track.map(scalar), grad_norm(&trainee, &grads))
        };
        let (a, b) = (losses(&grouped), losses(&one_by_one));
        eprintln!("{variant}: grouped {a:?}, one by one {b:?}");
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-5 * y.abs().max(1.0);
        assert!(close(a.0, b.0) && close(a.1, b.1), "{variant}: {a:?} against {b:?}");
        assert_eq!(a.2.is_some(), variant == "gen2act");
        if let (Some(x), Some(y)) = (a.2, b.2) {
            assert!(close(x, y), "{variant}: track loss {x} against {y}");
        }
        assert!(close(a.3, b.3), "{variant}: gradient norm {} against {}", a.3, b.3);
        // In parts of whole episodes on two threads, the parts' gradients added: the same.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("pool");
        let step = |b: &trainer::data::Batch, parts| {
            let s = pool.install(|| {
                step_gradients(&trainee, b.clone(), parts, &c.model, &c.train, v.conditioning, dims, &device)
            });
            (f64::from(s.bc), f64::from(s.track), grad_norm(&trainee, &s.grads))
        };
        let whole = step(&grouped, 1);
        assert!(close(whole.0, a.1) && close(whole.2, a.3), "{variant}: one part is the batch {whole:?} {a:?}");
        for (b, parts) in [(&grouped, 2), (&one_by_one, 2), (&one_by_one, 4)] {
            let split = step(b, parts);
            eprintln!("{variant}: {parts} parts {split:?}, whole {whole:?}");
            assert!(close(split.0, whole.0), "{variant}, {parts} parts: bc {} against {}", split.0, whole.0);
            assert!(close(split.1, whole.1), "{variant}, {parts} parts: track {} against {}", split.1, whole.1);
            assert!(close(split.2, whole.2), "{variant}, {parts} parts: gradient norm {} against {}", split.2, whole.2);
        }
    }
    let mut bad = small();
    bad.train.episode_samples = 3;
    let err = bad.validate().expect_err("3 does not divide 4");
    assert!(err.contains("train.episode_samples (3) must divide train.batch (4)"), "{err}");
}

#[test]
fn a_training_that_cannot_fit_in_memory_is_refused_before_it_writes_anything() {
    let mut c = small();
    c.train.batch = 4_000_000;
    let set = synthetic::demos(2, c.model.image, 8, 3);
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("never");
    let err = train(&run(&c, "gen2act", &set, &out), &mut Quiet).expect_err("too large");
    assert!(matches!(err, TrainError::Memory { .. }), "{err}");
    assert!(err.to_string().contains("is the largest that fits"), "{err}");
    assert!(!out.exists(), "nothing written");
}

/// `other` computes the losses and gradient norm of `flex` on the same weights and batches,
/// to 1e-4 of each (three steps' batches of Gen2Act with its track heads).
#[cfg(any(feature = "ndarray", feature = "tch"))]
fn gives_the_losses_and_gradients_of_flex(other: burn::tensor::Device, name: &str) {
    use burn::module::{ModuleMapper, Param};
    use burn::tensor::Device;
    struct To(Device);
    impl ModuleMapper for To {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let device = self.0.clone();
            p.map(|t| Tensor::from_data(t.into_data(), &device).require_grad())
        }
    }
    let c = small();
    let set = synthetic::demos(4, c.model.image, 8, 3);
    let flex = Device::flex().autodiff();
    let other = other.autodiff();
    let v = Variant::named("gen2act").expect("gen2act");
    let on_flex = init_trainee(&c, v, &set, &flex);
    let on_other = on_flex.clone().map(&mut To(other.clone()));
    let mixture = Mixture::new(&set.demos, &[]).expect("mixture");
    let dims = set.action_space.dims.len();
    for step in 1..=3 {
        let batch = build_batch(&set, &mixture, &c.model, &c.train, v.conditioning, step);
        let run = |t: &Trainee, d: &burn::tensor::Device| {
            let s = step_gradients(t, batch.clone(), 1, &c.model, &c.train, v.conditioning, dims, d);
            (f64::from(s.bc), f64::from(s.track), grad_norm(t, &s.grads))
        };
        let (a, b) = (run(&on_flex, &flex), run(&on_other, &other));
        eprintln!("step {step}: flex {a:?}, {name} {b:?}");
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-4 * y.abs().max(1.0);
        assert!(close(a.0, b.0) && close(a.1, b.1) && close(a.2, b.2), "step {step}: flex {a:?}, {name} {b:?}");
    }
}

/// burn's ndarray backend (the trainer's `ndarray` or `openblas` feature).
#[cfg(feature = "ndarray")]
#[test]
#[allow(deprecated)]
fn the_ndarray_backend_gives_the_losses_and_gradients_of_flex() {
    gives_the_losses_and_gradients_of_flex(burn::tensor::Device::ndarray(), "ndarray");
}

/// burn's LibTorch backend on the CPU (the trainer's `tch` feature; scripts/libtorch.sh).
#[cfg(feature = "tch")]
#[test]
#[allow(deprecated)]
fn the_libtorch_backend_gives_the_losses_and_gradients_of_flex() {
    gives_the_losses_and_gradients_of_flex(burn::tensor::Device::libtorch(), "libtorch");
}

/// A rollout's conditions keep the tokens of the frames their last step read; a step's logits
/// are the bits of the same step on a fresh condition that encodes all k frames, whether the
/// history slid by one frame, grew, jumped to other frames, or one environment came twice.
#[test]
fn kept_frame_tokens_give_the_logits_of_frames_encoded_afresh() {
    for keypoints in [0, 16] {
        kept_frame_tokens_with(keypoints);
    }
}

fn kept_frame_tokens_with(keypoints: usize) {
    let (p, set) = tiny_policy_with(3, keypoints);
    let (a, b) = (&set.demos[0], &set.demos[1]);
    let ca = p.condition(&a.video, "").expect("condition a");
    let cb = p.condition(&b.video, "").expect("condition b");
    let afresh =
        |frames: &[trainer::Image], c: &trainer::EnvCondition| p.logits(&[(frames, &c.clone())]).expect("afresh");
    for t in 1..=a.frames.len() {
        // `a` grows and slides one frame a step; `b` jumps back and forth.
        let hb: &[trainer::Image] = if t % 2 == 0 { &b.frames[..t.min(b.frames.len())] } else { &b.frames[..2] };
        let both = p.logits(&[(&a.frames[..t], &ca), (hb, &cb)]).expect("kept");
        let n = both.len() / 2;
        assert_eq!(both[..n], afresh(&a.frames[..t], &ca)[..], "env a at step {t}");
        assert_eq!(both[n..], afresh(hb, &cb)[..], "env b at step {t}");
    }
    // One condition twice in a batch, at two histories.
    let twice = p.logits(&[(&a.frames[..4], &ca), (&a.frames[..6], &ca)]).expect("twice");
    let n = twice.len() / 2;
    assert_eq!(twice[..n], afresh(&a.frames[..4], &ca)[..]);
    assert_eq!(twice[n..], afresh(&a.frames[..6], &ca)[..]);
}

/// Every decoder of a file another host wrote returns an error, never panics: a real
/// checkpoint cut short and with bytes changed, at a few hundred seeded places (the header,
/// the metadata, the policy's record), read as `Checkpoint::read` and `Policy::load` do.
#[test]
fn a_checkpoint_cut_or_changed_anywhere_is_refused_or_read_but_never_panics() {
    let mut c = small();
    c.train.steps = 1;
    c.train.checkpoint_every = 1;
    let set = synthetic::demos(2, c.model.image, 6, 2);
    let dir = tempfile::tempdir().expect("tmp");
    let s = train(&run(&c, "gen2act", &set, dir.path()), &mut Quiet).expect("train");
    let good = std::fs::read(&s.checkpoint).expect("checkpoint bytes");
    let path = dir.path().join("mangled.g2ackpt");
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut refused, mut read) = (0, 0);
    for case in 0..300u32 {
        let mut bytes = good.clone();
        // Most changes land in the first 4 KiB, where the header, lengths and metadata are.
        for _ in 0..1 + next() % 4 {
            let span = if next() % 4 == 0 { bytes.len() } else { bytes.len().min(4096) } as u64;
            let at = (next() % span) as usize;
            bytes[at] ^= (1 + next() % 255) as u8;
        }
        if case % 3 == 0 {
            bytes.truncate((next() % bytes.len() as u64) as usize);
        }
        std::fs::write(&path, &bytes).expect("write");
        let outcome = std::panic::catch_unwind(|| {
            let ck = Checkpoint::read(&path, true).is_ok();
            let policy = Policy::load(&path).is_ok();
            ck && policy
        });
        match outcome {
            Ok(true) => read += 1,
            Ok(false) => refused += 1,
            Err(_) => panic!("case {case}: reading a mangled checkpoint panicked"),
        }
    }
    assert!(refused > 100, "{refused} refused, {read} read");
}
