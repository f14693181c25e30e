//! Two-stage sampling (METHOD.md §6): determinism per seed, independence of the samples
//! drawn beside each other, the residual from the sampled maps (not the ground truth),
//! the windows' inpainting and crossfade and one denoising chain on oracles, trajectory files, and the refusals.

use crate::common;

use schemas::tables::frames;
use std::path::Path;
use train::data::{PrepData, Values};
use train::sample::{SampleOptions, Sampler, SequenceInput, over_windows, stitch, window_plan};

fn device() -> burn::tensor::Device {
    train::learn::device::open("flex").unwrap().autodiff()
}

fn data() -> PrepData {
    PrepData::open(&common::prepared()).unwrap()
}

fn options(samples: usize, seed: u64, gt_contact: bool) -> SampleOptions {
    SampleOptions { steps: None, samples, seed, overlap: None, gt_contact, update: Default::default(), batch: 1 }
}

fn input(data: &PrepData, prefix: &str) -> SequenceInput {
    let index = data.sequences.iter().position(|s| s.id.starts_with(prefix)).unwrap();
    SequenceInput::from_data(data, index).unwrap()
}

fn max_difference(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).filter(|(x, y)| !(x.is_nan() && y.is_nan())).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn sampling_is_deterministic_for_a_seed_and_differs_across_seeds() {
    let _device = common::device_lock();
    let (r1, r2) = common::runs();
    let data = data();
    let input = input(&data, "arctic");
    assert!(input.frames > 16, "a sequence longer than the window: {} frames", input.frames);
    let sampler = Sampler::open(r1, r2, &data, &device(), options(2, 5, false)).unwrap();
    let (first, _) = sampler.sample(&input).unwrap();
    let (again, _) = sampler.sample(&input).unwrap();
    assert_eq!(first, again, "the same seed, the same samples");
    assert_eq!((first[0].seed, first[1].seed), (5, 6));
    assert!(max_difference(&first[0].hand, &first[1].hand) > 1e-3, "two seeds, two samples");
    assert!(max_difference(&first[0].contact, &first[1].contact) > 1e-3);
    for s in &first {
        assert_eq!(s.hand.len(), input.frames * 198);
        let present = input.present();
        for f in 0..input.frames {
            for h in 0..2 {
                let values = &s.hand[(2 * f + h) * 99..(2 * f + h + 1) * 99];
                assert!(if present[2 * f + h] {
                    values.iter().all(|x| x.is_finite())
                } else {
                    values.iter().all(|x| x.is_nan())
                });
            }
        }
        assert!(s.contact.iter().all(|c| (0.0..=1.0).contains(c)));
    }
    // sample 1 of seed 5 is sample 0 of seed 6, drawn alone: the same bits
    let alone = Sampler::open(r1, r2, &data, &device(), options(1, 6, false)).unwrap();
    let (single, _) = alone.sample(&input).unwrap();
    assert_eq!(max_difference(&single[0].hand, &first[1].hand), 0.0);
    assert_eq!(single[0].contact, first[1].contact);
}

#[test]
fn the_residual_comes_from_the_sampled_maps_not_from_the_ground_truth() {
    let _device = common::device_lock();
    let (r1, r2) = common::runs();
    let data = data();
    let input = input(&data, "grab");
    // the ground truth's hands and contact information replaced by other values
    let mut swapped = input.clone();
    let edit = |name: &str, columns: &mut train::data::Columns| match &mut columns.get_mut(name).unwrap().1 {
        Values::F32(v) => v.iter_mut().for_each(|x| *x = 1.0 - *x * 0.5),
        Values::U16(v) => v.iter_mut().for_each(|x| *x = (*x + 101) % 778),
        Values::Bool(_) => unreachable!(),
    };
    for name in
        [frames::HAND, frames::CONTACT, frames::NEAREST_VERTEX, frames::CORRESPONDENCE, frames::CORRESPONDENCE_WEIGHT]
    {
        edit(name, &mut swapped.columns);
    }
    let sampler = Sampler::open(r1, r2, &data, &device(), options(1, 0, false)).unwrap();
    let (a, _) = sampler.sample(&input).unwrap();
    let (b, _) = sampler.sample(&swapped).unwrap();
    assert_eq!(a, b, "nothing of the ground truth's hands or maps enters sampling");
    // the ground-truth path reads them: the same swap changes its hands
    let from_truth = Sampler::open(r1, r2, &data, &device(), options(1, 0, true)).unwrap();
    let (c, _) = from_truth.sample(&input).unwrap();
    let (d, _) = from_truth.sample(&swapped).unwrap();
    assert!(max_difference(&c[0].hand, &d[0].hand) > 1e-4);
    assert_eq!(
        c[0].contact,
        input
            .floats(frames::CONTACT)
            .iter()
            .zip(input.present().iter().flat_map(|&p| [p; 512]))
            .map(|(&c, p)| if p { c } else { 0.0 })
            .collect::<Vec<f32>>()
    );
    // and with the ground truth's maps, the correspondences are the shards' own
    let Values::U16(truth) = &input.columns[frames::CORRESPONDENCE].1 else { unreachable!() };
    let weights = input.floats(frames::CORRESPONDENCE_WEIGHT);
    for k in 0..truth.len() {
        if weights[k] > 0.0 {
            assert_eq!(c[0].correspondence[k], truth[k], "j* at {k}");
            assert!((c[0].correspondence_weight[k] - weights[k]).abs() < 1e-5);
        }
    }
}

#[test]
fn windows_overlap_and_stitch_without_a_jump() {
    // the plan: windows of 16 sharing 4 frames, the last aligned to the end
    assert_eq!(window_plan(10, 16, 4), vec![(0, 0)]);
    assert_eq!(window_plan(16, 16, 4), vec![(0, 0)]);
    assert_eq!(window_plan(30, 16, 4), vec![(0, 0), (12, 4), (14, 14)]);
    assert_eq!(window_plan(40, 16, 4), vec![(0, 0), (12, 4), (24, 4)]);
    for n in 17..200 {
        let plan = window_plan(n, 16, 4);
        let mut end = 0;
        for &(start, known) in &plan {
            assert!(known < 16 && (start == 0 || known >= 4), "{n}: {plan:?}");
            assert_eq!(end, if start == 0 { 0 } else { start + known });
            end = start + 16;
        }
        assert_eq!(end, n, "the last window ends at the end");
    }
    // two windows of a smooth ramp that disagree by an offset of 1: the stitched sequence
    // steps by at most offset/(known+1) plus the ramp's own step, never by the offset
    let (width, length, known) = (3, 16, 4);
    let ramp =
        |f: usize, offset: f32| -> Vec<f32> { (0..width).map(|c| 0.01 * f as f32 + c as f32 + offset).collect() };
    let mut out = vec![0.0f32; 28 * width];
    let first: Vec<f32> = (0..length).flat_map(|f| ramp(f, 0.0)).collect();
    stitch(&mut out, width, &first, 0, 0, length);
    let second: Vec<f32> = (0..length).flat_map(|f| ramp(12 + f, 1.0)).collect();
    stitch(&mut out, width, &second, 12, known, length);
    let steps: Vec<f32> = (1..28).map(|f| (out[f * width] - out[(f - 1) * width]).abs()).collect();
    let bound = 1.0 / (known + 1) as f32 + 0.01 + 1e-6;
    assert!(steps.iter().all(|&s| s <= bound), "{steps:?}");
    assert_eq!(out[11 * width], first[11 * width], "before the overlap: the first window");
    assert_eq!(out[16 * width], second[4 * width], "after it: the second");
    // without the crossfade the seam would jump by the offset
    let mut hard = out.clone();
    stitch(&mut hard, width, &second, 12, 0, length);
    assert!((hard[12 * width] - hard[11 * width]).abs() > 0.9);
}

fn values(t: burn::tensor::Tensor<3>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn windows_are_inpainted_from_the_stitched_frames_and_crossfaded_exactly() {
    let _device = common::device_lock();
    let device = train::learn::device::open("flex").unwrap();
    // an oracle for window k of sample j: at its frame f and channel c, 10^k·(j+1) + c + f/10
    let value = |k: usize, j: usize, f: usize, c: usize| {
        (10f64.powi(k as i32) * (j + 1) as f64 + c as f64 + 0.1 * f as f64) as f32
    };
    let (width, samples, length) = (2, 2, 6);
    for (frames, overlap) in [(10, 2), (9, 2), (11, 4), (5, 2)] {
        let plan = window_plan(frames, length, overlap);
        let mut seen = Vec::new();
        let out = over_windows(frames, length, overlap, samples, width, &device, &mut |k, start, known| {
            seen.push((k, start, known.map(|(x0, mask)| (values(x0), values(mask)))));
            (0..samples * length * width)
                .map(|i| value(k, i / (length * width), (i / width) % length, i % width))
                .collect()
        });
        assert_eq!(
            seen.iter().map(|s| (s.0, s.1)).collect::<Vec<_>>(),
            plan.iter().enumerate().map(|(k, p)| (k, p.0)).collect::<Vec<_>>()
        );
        // the stitched frames, window by window: over the first `known` frames a window
        // shares, a linear crossfade with weight (f+1)/(known+1) on it, then it alone; a
        // window is given the stitched values of the frames it shares, masked 1
        let mut want = vec![vec![0f64; frames * width]; samples];
        for (k, &(start, known)) in plan.iter().enumerate() {
            let given = &seen[k].2;
            assert_eq!(given.is_some(), known > 0, "{frames} frames, window {k}");
            for (j, wanted) in want.iter_mut().enumerate() {
                for f in 0..length {
                    for c in 0..width {
                        let at = (j * length + f) * width + c;
                        if let Some((x0, mask)) = given {
                            let expected =
                                if f < known { (wanted[(start + f) * width + c] as f32, 1.0) } else { (0.0, 0.0) };
                            assert!(
                                (x0[at] - expected.0).abs() <= 1e-5 * expected.0.abs() && mask[at] == expected.1,
                                "{frames} frames, window {k}: sample {j} frame {f}: given {} (mask {}), want {expected:?}",
                                x0[at],
                                mask[at]
                            );
                        }
                        if start + f < frames {
                            let a = if f < known { (f + 1) as f64 / (known + 1) as f64 } else { 1.0 };
                            let slot = &mut wanted[(start + f) * width + c];
                            *slot = (1.0 - a) * *slot + a * f64::from(value(k, j, f, c));
                        }
                    }
                }
            }
        }
        for j in 0..samples {
            for (i, (got, w)) in out[j].iter().zip(&want[j]).enumerate() {
                let got = f64::from(*got);
                assert!((got - w).abs() <= 1e-5 * w.abs(), "{frames} frames: sample {j} value {i}: {got} vs {w}");
            }
        }
    }
    // the plans the cases above walk through: two windows, a last one that shares more,
    // four windows (the third inpainted from crossfaded frames), one padded window
    assert_eq!(window_plan(10, 6, 2), vec![(0, 0), (4, 2)]);
    assert_eq!(window_plan(9, 6, 2), vec![(0, 0), (3, 3)]);
    assert_eq!(window_plan(11, 6, 4), vec![(0, 0), (2, 4), (4, 4), (5, 5)]);
    assert_eq!(window_plan(5, 6, 2), vec![(0, 0)]);
}

/// The cosine schedule's ᾱ at base step i of `t` (DDPM's `betas_for_alpha_bar` product),
/// computed here from the formula.
fn alpha_bar_at(i: usize, t: usize) -> f64 {
    let f = |s: f64| ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
    (0..=i).map(|k| 1.0 - (1.0 - f((k + 1) as f64 / t as f64) / f(k as f64 / t as f64)).min(0.999)).product()
}

#[test]
fn one_denoising_chain_is_the_posterior_of_the_prediction_with_inpainting_and_padding() {
    let _device = common::device_lock();
    use burn::tensor::{Bool, Tensor, TensorData};
    let device = train::learn::device::open("flex").unwrap();
    // a base schedule of three steps, so that the middle posterior mixes x̂0 and x_t and
    // the last β is clipped at 0.999 (respacing has its own tests)
    let schedule = train::learn::diffusion::Schedule::cosine(3);
    assert_eq!(schedule.timesteps, vec![0, 1, 2]);
    let (s, l, w) = (2, 3, 2);
    let n = s * l * w;
    let tensor = |v: Vec<f64>| {
        Tensor::<3>::from_data(TensorData::new(v.iter().map(|&x| x as f32).collect::<Vec<f32>>(), [s, l, w]), &device)
    };
    // noise(k, purpose): a fixed pattern per (k, purpose)
    let eps = |k: usize, purpose: u64| -> Vec<f64> {
        (0..n).map(|i| ((i as f64 + 1.0) * (k as f64 + 2.0) * (purpose as f64 + 3.0)).sin()).collect()
    };
    // sample 1's last frame is padding; frame 0 of both is known
    let valid =
        Tensor::<2, Bool>::from_data(TensorData::new(vec![true, true, true, true, true, false], [s, l]), &device);
    let frame_valid = |i: usize| !(i / (l * w) == 1 && (i / w) % l == 2);
    let is_known = |i: usize| (i / w).is_multiple_of(l);
    let known_x0: Vec<f64> = (0..n).map(|i| if is_known(i) { 0.5 + i as f64 * 0.1 } else { 0.0 }).collect();
    let mask: Vec<f64> = (0..n).map(|i| f64::from(u8::from(is_known(i)))).collect();
    // the oracle's x̂0 does not depend on its input; post adds 1
    let oracle: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).cos()).collect();
    let calls = std::cell::RefCell::new(Vec::new());
    let conditions = std::cell::RefCell::new(Vec::new());
    let out = train::sample::denoise(
        &|x, t, c| {
            calls.borrow_mut().push((values(x), t.to_vec()));
            conditions.borrow_mut().push(values(c));
            tensor(oracle.clone())
        },
        &schedule,
        train::learn::diffusion::Update::Ddpm,
        [s, l, w],
        &valid,
        Some((tensor(known_x0.clone()), tensor(mask.clone()))),
        &mut |x| x.clone() * 2.0,
        &|x0| x0 + 1.0,
        &|k, purpose| tensor(eps(k, purpose)),
    );
    // by hand: ᾱ of steps 0, 1, 2, β' from consecutive ᾱ, the posterior
    // μ = β'√ᾱ_prev/(1−ᾱ)·x̂0 + (1−ᾱ_prev)√(1−β')/(1−ᾱ)·x_t, σ² = β'(1−ᾱ_prev)/(1−ᾱ)
    let kept = [0, 1, 2].map(|i| alpha_bar_at(i, 3));
    let inpaint = |x: &[f64], k: usize| -> Vec<f64> {
        let (a, e) = (kept[k], eps(k, 1));
        (0..n).map(|i| if is_known(i) { a.sqrt() * known_x0[i] + (1.0 - a).sqrt() * e[i] } else { x[i] }).collect()
    };
    let pad = |x: Vec<f64>| -> Vec<f64> {
        x.iter().enumerate().map(|(i, v)| if frame_valid(i) { *v } else { 0.0 }).collect()
    };
    let mut x = pad(eps(3, 0));
    let mut inputs = Vec::new();
    for k in (0..3).rev() {
        x = inpaint(&x, k);
        inputs.push(x.clone());
        let (a, prev) = (kept[k], if k == 0 { 1.0 } else { kept[k - 1] });
        let beta = 1.0 - a / prev;
        let (c1, c2) = (beta * prev.sqrt() / (1.0 - a), (1.0 - prev) * (1.0 - beta).sqrt() / (1.0 - a));
        let sigma = if k == 0 { 0.0 } else { (beta * (1.0 - prev) / (1.0 - a)).sqrt() };
        let e = eps(k, 2);
        x = pad((0..n).map(|i| c1 * (oracle[i] + 1.0) + c2 * x[i] + sigma * e[i]).collect());
        if k == 1 {
            assert!(c2 > 0.1 && c1 > 0.1, "the middle step mixes both: {c1}, {c2}");
        }
    }
    let calls = calls.into_inner();
    assert_eq!(
        calls.iter().map(|c| c.1.clone()).collect::<Vec<_>>(),
        vec![vec![2, 2], vec![1, 1], vec![0, 0]],
        "the network sees the base steps"
    );
    let close = |got: &[f32], want: &[f64], what: &str| {
        for (i, (g, e)) in got.iter().zip(want).enumerate() {
            assert!((f64::from(*g) - e).abs() <= 2e-6 * (1.0 + e.abs()), "{what}[{i}]: {g} vs {e}");
        }
    };
    let conditions = conditions.into_inner();
    for (k, (call, input)) in calls.iter().zip(&inputs).enumerate() {
        close(&call.0, input, &format!("call {k}: x_t, inpainted"));
        close(&conditions[k], &input.iter().map(|x| 2.0 * x).collect::<Vec<_>>(), &format!("call {k}: its condition"));
    }
    // at step 0 the posterior mean is x̂0 itself (β'_0 = 1 − ᾱ_0, ᾱ_prev = 1), without noise
    let x0 = x;
    close(&values(out), &x0, "x_0");
}

#[test]
fn mismatched_runs_and_unknown_sequences_are_refused_by_name() {
    let _device = common::device_lock();
    let (r1, r2) = common::runs();
    let data = data();
    // the stages swapped
    let text = Sampler::open(r2, r1, &data, &device(), options(1, 0, false)).err().unwrap().to_string();
    assert!(text.contains("the run trains stage2, but stage1"), "{text}");
    // a stage-2 run trained on other data: both values named
    let other = std::env::temp_dir().join(format!("manidext-sample-other-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&other);
    copy_dir(r2, &other);
    let path = other.join("run.json");
    let mut record: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    record["data"]["embedding_hash"] = "0123abcd".into();
    std::fs::write(&path, serde_json::to_vec(&record).unwrap()).unwrap();
    let text = Sampler::open(r1, &other, &data, &device(), options(1, 0, false)).err().unwrap().to_string();
    assert!(
        text.contains("different data") && text.contains("0123abcd") && text.contains(&data.identity.embedding_hash),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&other);
    // a sequence that is not in the data: near matches
    let wanted = data.sequences[0].id.replacen('/', "_", 1);
    let text = train::sample::choose(&data, &[wanted], "test").err().unwrap().to_string();
    assert!(text.contains("near matches") && text.contains(&data.sequences[0].id), "{text}");
    assert_eq!(train::sample::choose(&data, &[data.sequences[1].id.clone()], "x").unwrap(), vec![1]);
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// ψ of a trajectory file's input against the data's own (`what` names it in failures):
/// the motion and the BPS, to what f32 storage of the poses and vertices leaves.
fn assert_same_condition(read: &SequenceInput, input: &SequenceInput, what: &str) {
    for (name, tolerance) in [
        (frames::ANGULAR_VELOCITY, 1e-4),
        (frames::LINEAR_VELOCITY, 1e-5),
        (frames::ARTICULATION_VELOCITY, 1e-5),
        (frames::BPS_CENTER, 1e-5),
        (frames::BPS, 1e-4),
    ] {
        let d = max_difference(read.floats(name), input.floats(name));
        assert!(d < tolerance, "{what} {name}: {d}");
    }
}

#[test]
fn a_trajectory_file_gives_the_condition_prep_gives_the_same_motion() {
    let _device = common::device_lock();
    let data = data();
    for prefix in ["arctic", "hoi4d"] {
        let input = input(&data, prefix);
        let dir = std::env::temp_dir().join(format!("manidext-trajectory-{prefix}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("motion.txt");
        std::fs::write(&file, common::trajectory_of(&input)).unwrap();
        let read = train::sample::trajectory::read(&file, &data).unwrap();
        assert_eq!(
            (read.frames, read.dataset.as_str(), read.object.as_str()),
            (input.frames, input.dataset.as_str(), input.object.as_str())
        );
        assert_eq!(read.id, "trajectory/motion");
        assert_same_condition(&read, &input, prefix);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn bad_trajectory_files_are_refused_with_the_line_and_field() {
    let objects = vec![("arctic".to_owned(), "box".to_owned())];
    let path = Path::new("t.txt");
    let parse = |text: &str| {
        train::sample::trajectory::parse(path, text, &objects).err().map(|e| e.to_string()).unwrap_or_default()
    };
    let good = "1 0 0 0 1 0 0 0 1 0 0 0.5 0";
    assert!(
        train::sample::trajectory::parse(path, &format!("object = arctic/box\n{good}\n{good}\n"), &objects).is_ok()
    );
    let text = parse(&format!("object = arctic/box\n{good}\n1 0 0 0 1 0 0 0 1 0 NaN 0.5 0\n"));
    assert!(text.contains("line 3") && text.contains("field 11 (ty)"), "{text}");
    let text = parse(&format!("object = arctic/box\n# a comment\n{good}\n1 0.1 0 0 1 0 0 0 1 0 0 0.5 0\n"));
    assert!(text.contains("line 4") && text.contains("not a rotation"), "{text}");
    let text = parse("object = arctic/box\n-1 0 0 0 1 0 0 0 1 0 0 0.5 0\n");
    assert!(text.contains("line 2") && text.contains("det"), "a reflection: {text}");
    let text = parse(&format!("object = arctic/boxx\n{good}\n"));
    assert!(text.contains("line 1") && text.contains("arctic/box"), "near match named: {text}");
    let text = parse(&format!("object = arctic/box\n{good} 7\n"));
    assert!(text.contains("line 2") && text.contains("14 numbers"), "{text}");
    let text = parse(&format!("{good}\n"));
    assert!(text.contains("no `object"), "{text}");
    let text = parse(&format!("object = arctic/box\nspeed = 3\n{good}\n"));
    assert!(text.contains("line 2") && text.contains("unknown setting"), "{text}");
}

#[test]
fn the_stage2_condition_from_the_ground_truths_maps_is_the_one_training_builds_bit_for_bit() {
    let _device = common::device_lock();
    use burn::tensor::{Tensor, TensorData};
    use std::sync::Arc;
    use train::learn::stage2::{self, Stage2Config, TARGET};
    use train::run::{Stage, TrainConfig};
    let data = Arc::new(data());
    let device = train::learn::device::open("flex").unwrap();
    let config = TrainConfig { stage2: Stage2Config::default(), ..TrainConfig::default() };
    let stage = train::learn::stage2::Stage2::open(&data, &config, &device).unwrap();
    let (length, dim) = (120, data.embedding_dim);
    // ARCTIC (two hands), GRAB (a template, padded frames), HOI4D (no left hand)
    for prefix in ["arctic/s01/box_use", "grab/s1/cylinder", "hoi4d/"] {
        // training: the loader's window of the shards, masking off
        let trained = common::windows_of(&data, &[(prefix, 0)], length, &stage2::COLUMNS);
        let batch = stage.batch(&trained, &stage2::contexts(&data, &trained), &device);
        // sampling: the ground truth's maps as stage 1 would give them, turned into stage 2's
        // inputs as the sampler does, in the sampler's window
        let input = input(&data, prefix);
        let maps = train::sample::ground_truth_maps(&input, &data.embedding, dim);
        let replaced = train::sample::stage2_inputs(&input, &data.embedding, dim, &maps);
        let window = input.window(0, length, &replaced);
        let context = stage2::WindowContext {
            basis: &input.basis,
            templates: [0, 1].map(|h| input.templates[h].as_deref()),
            object: None,
        };
        let sampled = stage.batch(&[window], &[context], &device);
        // the same noisy hands in both (the sampler's batch holds no hands)
        let mut rng = pipeline::geometry::rng::SplitMix64::new(3);
        let noise: Vec<f32> =
            (0..length * TARGET).map(|_| (rng.next_53() / (1u64 << 53) as f64 - 0.5) as f32 * 0.02).collect();
        let z_t = batch.z.clone() + Tensor::<3>::from_data(TensorData::new(noise, [1, length, TARGET]), &device);
        let keep = Tensor::<2>::ones([1, length], &device);
        let a: Vec<f32> = stage.condition(&z_t, &batch, &keep).into_data().try_to_vec().unwrap();
        let b: Vec<f32> = stage.condition(&z_t, &sampled, &keep).into_data().try_to_vec().unwrap();
        let differ = a.iter().zip(&b).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
        assert_eq!(differ, 0, "{prefix}: {differ} of {} condition values differ", a.len());
        // and the condition's E_map is zero wherever C ≤ 0.5, in contact it is E[nearest_vertex]
        let width = stage.condition_width();
        let (c_at, e_at) = (train::learn::stage1::CONDITION, train::learn::stage1::CONDITION + 1024);
        let (mut touching, mut gated) = (0, 0);
        for f in 0..input.frames.min(length) {
            let row = &a[f * width..(f + 1) * width];
            for q in 0..1024 {
                let e = &row[e_at + q * dim..e_at + (q + 1) * dim];
                if row[c_at + q] > 0.5 {
                    touching += 1;
                    assert!(e.iter().any(|x| *x != 0.0), "{prefix} frame {f} point {q}: E_map in contact");
                } else {
                    gated += 1;
                    assert!(e.iter().all(|x| *x == 0.0), "{prefix} frame {f} point {q}: E_map gated by C ≤ 0.5");
                }
            }
        }
        assert!(touching > 0 && gated > 0, "{prefix}: {touching} points in contact, {gated} not");
    }
}

fn own_mesh_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-own-mesh-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    copy_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/own_mesh"), &dir);
    dir
}

/// A trajectory file of a data sequence's own poses, its `object = ...` line replaced by
/// `settings`.
fn with_mesh(input: &SequenceInput, settings: &str) -> String {
    let text = common::trajectory_of(input);
    let object = format!("object = {}/{}\n", input.dataset, input.object);
    assert!(text.contains(&object));
    text.replace(&object, settings)
}

/// Issue 39: a dataset's object exported by trimesh (ARCTIC's box as two OBJ parts with the
/// hinge prep uses, GRAB's cube as PLY), moved by a data sequence's own poses, gives the
/// shards' ψ; the generated folder keeps a copy of the mesh, which eval and view then use.
#[test]
fn an_own_mesh_gives_the_condition_prep_gives_its_object() {
    let _device = common::device_lock();
    let data = data();
    let cases = [
        ("arctic", "box", "mesh = box_base.obj\npart = box_lid.obj\naxis = 0 0 -1\npivot = 0 0 0\ndataset = arctic\n"),
        ("grab", "cubesmall", "mesh = cubesmall.ply\ndataset = grab\n"),
    ];
    for (dataset, object, settings) in cases {
        let index = data.sequences.iter().position(|s| s.dataset == dataset && s.object == object).unwrap();
        let input = SequenceInput::from_data(&data, index).unwrap();
        let dir = own_mesh_dir(dataset);
        let file = dir.join("motion.txt");
        std::fs::write(&file, with_mesh(&input, settings)).unwrap();
        let read = train::sample::trajectory::read(&file, &data).unwrap();
        assert_eq!((read.frames, read.dataset.as_str()), (input.frames, dataset));
        let (own, problems) = read.mesh.as_ref().expect("an own mesh");
        assert!(problems.is_empty(), "trimesh's export of a closed mesh is closed: {problems:?}");
        assert_eq!(own.files.len(), if dataset == "arctic" { 2 } else { 1 });
        if dataset == "arctic" {
            let a = read.floats(frames::ARTICULATION);
            assert!(a.iter().any(|x| x.abs() > 0.05), "the box opens in this sequence: the lid's hinge is exercised");
        }
        assert_same_condition(&read, &input, dataset);
        let _ = std::fs::remove_dir_all(&dir);
    }
    // sampled, the folder holds the mesh's copies, and eval scores the hands against them
    let (r1, r2) = common::runs();
    let index = data.sequences.iter().position(|s| s.dataset == "grab" && s.object == "cubesmall").unwrap();
    let input = SequenceInput::from_data(&data, index).unwrap();
    let dir = own_mesh_dir("sampled");
    let file = dir.join("cube.txt");
    std::fs::write(&file, with_mesh(&input, "mesh = cubesmall.ply\ndataset = grab\n")).unwrap();
    let own = train::sample::trajectory::read(&file, &data).unwrap();
    let sampler = Sampler::open(r1, r2, &data, &device(), options(1, 0, false)).unwrap();
    let out = dir.join("generated");
    let manifest = train::sample::generate(&sampler, &data, &[own], &out, &mut |_| {}).unwrap();
    let record = manifest.sequences[0].mesh.as_ref().expect("recorded");
    assert!(record.closed && record.files.len() == 1);
    let copy = std::fs::read(out.join(&record.files[0])).unwrap();
    assert_eq!(copy, std::fs::read(dir.join("cubesmall.ply")).unwrap(), "the copy is the file's bytes");
    // the same hands scored against the copy and against the data's own cube (the record
    // taken out of generated.json): the same metrics
    let device = train::learn::device::open("flex").unwrap();
    let evaluate = || train::eval::evaluate(&out, &data, &device, &Default::default(), &mut |_, _, _| {});
    let (_, mine) = evaluate().unwrap();
    let mut without = manifest.clone();
    without.sequences[0].mesh = None;
    without.sequences[0].object = "cubesmall".into();
    std::fs::write(out.join("generated.json"), serde_json::to_vec(&without).unwrap()).unwrap();
    let (_, theirs) = evaluate().unwrap();
    let (a, b) = (&mine[0].score, &theirs[0].score);
    assert_eq!(a.frames, input.frames as u64);
    assert!(a.contact_pairs > 0, "stage 1 asks for contact in some frames");
    assert_eq!((a.v_contact(), a.contact_pairs), (b.v_contact(), b.contact_pairs));
    let (pa, pb) = (a.pen().unwrap(), b.pen().unwrap());
    assert!((pa - pb).abs() <= 0.01 * pb.max(1e-3), "Pen {pa} against the data's cube's {pb}");
    std::fs::write(out.join("generated.json"), serde_json::to_vec(&manifest).unwrap()).unwrap();
    // a copy changed behind the folder's back is refused
    std::fs::write(out.join(&record.files[0]), b"ply\n").unwrap();
    let e =
        train::eval::evaluate(&out, &data, &device, &Default::default(), &mut |_, _, _| {}).unwrap_err().to_string();
    assert!(e.contains("changed since it was sampled"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 39: every bad mesh is refused with its file and what is wrong; an open or
/// non-manifold surface is named, and (issue 47) eval scores it all the same: Pen and the
/// penetration rate by its winding number.
#[test]
fn bad_own_meshes_are_refused_by_file_and_open_ones_are_scored_by_their_winding_number() {
    use train::sample::mesh::{OwnMesh, load, surface_problems};
    let dir = own_mesh_dir("bad");
    let base = std::fs::read_to_string(dir.join("box_base.obj")).unwrap();
    let write = |name: &str, text: &str| {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let err =
        |path: &Path| load("x", &OwnMesh { files: vec![path.to_owned()], hinge: None }).err().unwrap().to_string();
    // no faces
    let vertices: String = base.lines().filter(|l| l.starts_with("v ")).map(|l| format!("{l}\n")).collect();
    let e = err(&write("points.obj", &vertices));
    assert!(e.contains("points.obj") && e.contains("no faces"), "{e}");
    // NaN
    let e = err(&write("nan.obj", &base.replacen("v -0.12000000", "v nan", 1)));
    assert!(e.contains("nan.obj") && e.contains("not finite"), "{e}");
    // millimetres: every coordinate ×1000
    let mm: String = base
        .lines()
        .map(|l| match l.strip_prefix("v ") {
            Some(xyz) => {
                let c: Vec<String> =
                    xyz.split_whitespace().map(|x| (x.parse::<f64>().unwrap() * 1000.0).to_string()).collect();
                format!("v {}\n", c.join(" "))
            }
            None => format!("{l}\n"),
        })
        .collect();
    let e = err(&write("mm.obj", &mm));
    assert!(e.contains("mm.obj") && e.contains("millimetres") && e.contains("0.001"), "{e}");
    // a file that is not a mesh, and one of an unknown kind
    let e = err(&write("text.obj", "v 1 2\n"));
    assert!(e.contains("text.obj") && e.contains("three numbers"), "{e}");
    let e = err(&write("mesh.stl", "solid x\n"));
    assert!(e.contains("mesh.stl") && e.contains(".obj or .ply"), "{e}");
    // open: one face fewer; not manifold: a third face on an edge; flipped: a face turned
    let faces: Vec<usize> = base.lines().enumerate().filter(|(_, l)| l.starts_with("f ")).map(|(k, _)| k).collect();
    let lines: Vec<&str> = base.lines().collect();
    let without = |k: usize| -> String {
        lines.iter().enumerate().filter(|(i, _)| *i != k).map(|(_, l)| format!("{l}\n")).collect()
    };
    let open = write("open.obj", &without(faces[0]));
    let (object, problems) = load("open", &OwnMesh { files: vec![open.clone()], hinge: None }).unwrap();
    assert!(problems.len() == 1 && object.model.faces.len() == faces.len() - 1, "{problems:?}");
    assert!(problems[0].contains("open.obj") && problems[0].contains("3 edge(s) open"), "{problems:?}");
    assert_eq!(
        surface_problems(&[[0, 1, 2], [0, 2, 1], [0, 1, 3]]).unwrap(),
        "2 edge(s) open (in one face only), 1 edge(s) in more than two faces (not manifold)"
    );
    assert_eq!(surface_problems(&[[0, 1, 2], [0, 2, 1]]), None, "two faces back to back: closed");
    assert_eq!(
        surface_problems(&[[0, 1, 2], [0, 1, 2]]).unwrap(),
        "3 edge(s) in two faces that turn the same way (inconsistent orientation)"
    );
    // a trajectory naming an open part: sampling goes on, eval scores Pen for it
    let data = data();
    let index = data.sequences.iter().position(|s| s.dataset == "arctic" && s.object == "box").unwrap();
    let input = SequenceInput::from_data(&data, index).unwrap();
    let lid = std::fs::read_to_string(dir.join("box_lid.obj")).unwrap();
    let first_face = lid.lines().position(|l| l.starts_with("f ")).unwrap();
    let open_lid: String =
        lid.lines().enumerate().filter(|(i, _)| *i != first_face).map(|(_, l)| format!("{l}\n")).collect();
    write("lid_open.obj", &open_lid);
    let file = write(
        "open.txt",
        &with_mesh(
            &input,
            "mesh = box_base.obj\npart = lid_open.obj\naxis = 0 0 -1\npivot = 0 0 0\ndataset = arctic\n",
        ),
    );
    let read = train::sample::trajectory::read(&file, &data).unwrap();
    let problems = &read.mesh.as_ref().unwrap().1;
    assert!(problems.len() == 1 && problems[0].contains("lid_open.obj"), "{problems:?}");
    let _device = common::device_lock();
    let (r1, r2) = common::runs();
    let sampler = Sampler::open(r1, r2, &data, &device(), options(1, 0, false)).unwrap();
    let out = dir.join("generated");
    let manifest = train::sample::generate(&sampler, &data, &[read], &out, &mut |_| {}).unwrap();
    assert!(!manifest.sequences[0].mesh.as_ref().unwrap().closed);
    let cpu = train::learn::device::open("flex").unwrap();
    let (_, rows) = train::eval::evaluate(&out, &data, &cpu, &Default::default(), &mut |_, _, _| {}).unwrap();
    assert!(rows.iter().all(|r| r.score.pen().is_some() && r.score.penetration_rate().is_some()), "Pen scored");
    assert!(rows.iter().all(|r| r.score.frames == input.frames as u64));
    // trajectory settings that do not fit together
    let objects = vec![("arctic".to_owned(), "box".to_owned())];
    let parse = |text: &str| {
        train::sample::trajectory::parse(&dir.join("t.txt"), text, &objects)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    let good = "1 0 0 0 1 0 0 0 1 0 0 0.5 0";
    let e = parse(&format!("object = arctic/box\nmesh = a.obj\n{good}\n"));
    assert!(e.contains("line 2") && e.contains("not both"), "{e}");
    let e = parse(&format!("mesh = a.obj\npart = b.obj\n{good}\n"));
    assert!(e.contains("line 2") && e.contains("axis"), "{e}");
    let e = parse(&format!("mesh = a.obj\naxis = 0 0 1\n{good}\n"));
    assert!(e.contains("line 2") && e.contains("part = PATH"), "{e}");
    let e = parse(&format!("mesh = a.obj\npart = b.obj\naxis = 0 0\npivot = 0 0 0\n{good}\n"));
    assert!(e.contains("line 3") && e.contains("three finite numbers"), "{e}");
    let e = parse(&format!("object = arctic/box\npart = b.obj\n{good}\n"));
    assert!(e.contains("line 2") && e.contains("go with `mesh"), "{e}");
    let ok =
        train::sample::trajectory::parse(&dir.join("t.txt"), &format!("mesh = sub/a.obj\n{good}\n"), &objects).unwrap();
    assert_eq!(ok.mesh.unwrap().files, vec![dir.join("sub/a.obj")], "relative to the file's folder");
    assert_eq!(ok.object, "a");
    // a rigid mesh given an articulation
    let file =
        write("rigid.txt", &format!("mesh = box_base.obj\ndataset = arctic\n{good}\n1 0 0 0 1 0 0 0 1 0 0 0.5 0.3\n"));
    let e = train::sample::trajectory::read(&file, &data).err().unwrap().to_string();
    assert!(e.contains("frame 2") && e.contains("one part"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 39: the windows of many sequences run through the denoisers together, and every
/// sample is the same bits as drawn alone (with the samples beside it, or with none:
/// `--samples 1` and `--seed` moved on), stage 1's maps and stage 2's hands, from sampled
/// maps and from the ground truth's; `generate` with any `batch` writes the same shards.
#[test]
fn sequences_sampled_together_are_the_bits_of_each_drawn_alone() {
    let _device = common::device_lock();
    let (r1, r2) = common::runs();
    let data = data();
    // one sequence of each dataset (of different lengths and window counts)
    let mut inputs: Vec<SequenceInput> = ["arctic", "grab", "hoi4d"]
        .iter()
        .map(|d| SequenceInput::from_data(&data, data.sequences.iter().position(|s| &s.dataset == d).unwrap()).unwrap())
        .collect();
    // a clip too: its windows end in another round than its sequence's
    let long = inputs.iter().max_by_key(|i| i.frames).unwrap().clone();
    assert!(long.frames > 40, "a sequence of several windows: {}", long.frames);
    inputs.push(long.clip(5, 21));
    let refs: Vec<&SequenceInput> = inputs.iter().collect();
    let bits = |s: &train::sample::generated::Sample| -> Vec<u32> {
        s.hand.iter().chain(&s.contact).chain(&s.correspondence_weight).map(|x| x.to_bits()).collect()
    };
    for gt in [false, true] {
        let sampler = Sampler::open(r1, r2, &data, &device(), options(2, 7, gt)).unwrap();
        let together = sampler.sample_many(&refs).unwrap();
        assert_eq!(together.len(), inputs.len());
        for (input, (samples, _)) in inputs.iter().zip(&together) {
            let (alone, _) = sampler.sample(input).unwrap();
            for (a, b) in alone.iter().zip(samples) {
                assert!(
                    bits(a) == bits(b) && a.correspondence == b.correspondence,
                    "{} sample {}: batched",
                    input.id,
                    a.sample
                );
            }
        }
        // sample 1 of seed 7 is sample 0 of seed 8 drawn alone
        let single = Sampler::open(r1, r2, &data, &device(), options(1, 8, gt)).unwrap();
        for (input, (samples, _)) in inputs.iter().zip(&together).take(3) {
            let (one, _) = single.sample(input).unwrap();
            assert!(bits(&one[0]) == bits(&samples[1]), "{}: drawn alone", input.id);
        }
    }
    // generate: batch 1 and batch 32 write the same shards
    let dir = std::env::temp_dir().join(format!("manidext-batch-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut hashes = Vec::new();
    for batch in [1, 32] {
        let sampler = Sampler::open(r1, r2, &data, &device(), SampleOptions { batch, ..options(2, 7, false) }).unwrap();
        let m = train::sample::generate(&sampler, &data, &inputs, &dir.join(batch.to_string()), &mut |_| {}).unwrap();
        hashes.push(m.sequences.iter().map(|s| s.sha256.clone()).collect::<Vec<_>>());
    }
    assert_eq!(hashes[0], hashes[1]);
    let _ = std::fs::remove_dir_all(&dir);
}
