//! Tab. 3's hand representations through training and sampling: data prepped with
//! `correspondence = "parts"` (d = 16) and `"vertex"` (d = 3) train both stages and sample
//! through the same code as the geodesic embedding, and a run refuses data of another
//! representation, naming both.

use crate::common;

use pipeline::embed::Correspondence;
use pipeline::prep::config::PrepConfig;
use pipeline::prep::job::{self, RunOptions};
use std::path::{Path, PathBuf};
use train::data::PrepData;
use train::sample::{SampleOptions, Sampler, SequenceInput};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-train-corr-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The HOI4D sample (two train sequences, one test) with `correspondence`.
fn prep(correspondence: Correspondence, out: &Path) {
    let config_path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/configs/check.toml");
    let mut config = PrepConfig::load(&config_path).unwrap();
    config.datasets.retain(|d| d.name == "hoi4d");
    config.correspondence = correspondence;
    config.out = out.to_owned();
    job::run(&config, &RunOptions::default(), &mut |_| {}).unwrap();
}

fn train(stage: u8, data: &Path, run: &Path, resume: bool) -> Result<(), train::run::RunError> {
    common::train_tiny(stage, data, run, resume)
}

fn device() -> burn::tensor::Device {
    train::learn::device::open("flex").unwrap().autodiff()
}

#[test]
fn parts_and_vertex_data_train_both_stages_and_sample() {
    let _device = common::device_lock();
    let base = temp("both");
    for (correspondence, dim) in [(Correspondence::Parts, 16), (Correspondence::Vertex, 3)] {
        let dir = base.join(correspondence.name());
        let data_dir = dir.join("data");
        prep(correspondence, &data_dir);
        let data = PrepData::open(&data_dir).unwrap();
        assert_eq!((data.identity.correspondence, data.embedding_dim), (correspondence, dim));
        let (r1, r2) = (dir.join("stage1"), dir.join("stage2"));
        train(1, &data_dir, &r1, false).unwrap();
        train(2, &data_dir, &r2, false).unwrap();
        let record: serde_json::Value = serde_json::from_slice(&std::fs::read(r1.join("run.json")).unwrap()).unwrap();
        assert_eq!(record["data"]["correspondence"], correspondence.name());
        // stage 1 predicts [C | E_map] of the data's width
        let (_, stage1) = train::run::open_trained::<train::learn::stage1::Stage1>(&r1, &data, &device()).unwrap();
        assert_eq!(train::run::Stage::widths(&stage1).0, 1024 * (1 + dim), "{correspondence}");
        let options = SampleOptions {
            steps: None,
            samples: 1,
            seed: 3,
            overlap: None,
            gt_contact: false,
            update: Default::default(),
            batch: 1,
        };
        let sampler = Sampler::open(&r1, &r2, &data, &device(), options).unwrap();
        let index = data.sequences.iter().position(|s| s.split == "test").unwrap();
        let input = SequenceInput::from_data(&data, index).unwrap();
        let (samples, _) = sampler.sample(&input).unwrap();
        let s = &samples[0];
        assert_eq!(s.hand.len(), input.frames * 198);
        let present = input.present();
        for f in 0..input.frames {
            for h in 0..2 {
                let values = &s.hand[(2 * f + h) * 99..(2 * f + h + 1) * 99];
                assert!(values.iter().all(|x| x.is_finite() == present[2 * f + h]), "frame {f} hand {h}");
            }
        }
        assert!(s.contact.iter().all(|c| (0.0..=1.0).contains(c)));
        assert!(s.nearest_vertex.iter().all(|&v| v < 778 || v == u16::MAX));
        assert!(s.correspondence_weight.iter().all(|w| (0.0..=1.0).contains(w)));
    }
    // a parts run refuses vertex data, naming both; and so does its resume
    let (parts, vertex) = (base.join("parts"), base.join("vertex"));
    let vertex_data = PrepData::open(&vertex.join("data")).unwrap();
    let options = SampleOptions {
        steps: None,
        samples: 1,
        seed: 0,
        overlap: None,
        gt_contact: false,
        update: Default::default(),
        batch: 1,
    };
    let text = Sampler::open(&parts.join("stage1"), &parts.join("stage2"), &vertex_data, &device(), options)
        .err()
        .unwrap()
        .to_string();
    assert!(text.contains("correspondence") && text.contains("vertex") && text.contains("parts"), "{text}");
    let text = train(1, &vertex.join("data"), &parts.join("stage1"), true).unwrap_err().to_string();
    assert!(text.contains("correspondence") && text.contains("vertex") && text.contains("parts"), "{text}");
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn a_geodesic_table_with_repeated_rows_is_refused_by_row() {
    let e = [0.5f32, 1.0, 2.0, 0.0, 0.5, 1.0];
    let text = train::learn::stage2::distinct_rows(&e, 2).unwrap_err();
    assert!(text.contains("rows 0 and 2"), "{text}");
    assert!(train::learn::stage2::distinct_rows(&e[..4], 2).is_ok());
}
