//! TensorBoard event files written by `RunLogger` are read back by the `tensorboard`
//! Python package (the pinned one in `.venv`, from requirements-test.txt): its
//! CRC-checking record reader and its `EventAccumulator` find every tag and step.

mod observe_support;

use iqrl_common::{rundir::RunDir, Config};
use iqrl_learner::metrics::RunLogger;

#[test]
fn event_files_are_read_back_by_tensorboard() {
    let tmp = tempfile::tempdir().unwrap();
    let run = RunDir::create(&Config::default(), Some(&tmp.path().join("run"))).unwrap();
    let log = RunLogger::new(&run).unwrap();
    for (i, step) in [2000u64, 4000, 6000].iter().enumerate() {
        let i = i as f64;
        log.train(
            *step,
            &[
                ("update", 1000.0 * i),
                ("q_loss", 0.5 / (i + 1.0)),
                ("rank_pct_1e-2", 40.0 + i),
                ("active_codebook_pct", 90.0 - i),
                ("updates_per_s", 200.0 + i),
            ],
        )
        .unwrap();
        log.eval(
            *step,
            &[("episode", i + 1.0), ("return_mean", 100.0 * i + 0.25), ("return_std", 3.0)],
        )
        .unwrap();
    }
    drop(log);

    let v = observe_support::read_tensorboard(&run.tb_dir());
    assert_eq!(v["file_version"], "brain.Event:2");
    assert_eq!(v["records"], 1 + 6, "file_version + 3 train rows + 3 eval rows");
    let scalars = v["scalars"].as_object().unwrap();
    let mut tags: Vec<&str> = scalars.keys().map(String::as_str).collect();
    tags.sort();
    assert_eq!(
        tags,
        [
            "eval/episode",
            "eval/return",
            "eval/return_std",
            "repr/active_codebook_pct",
            "repr/rank_pct_1e-2",
            "system/updates_per_s",
            "train/q_loss",
            "train/update",
        ]
    );
    let steps = |tag: &str| -> Vec<u64> {
        scalars[tag].as_array().unwrap().iter().map(|p| p[0].as_u64().unwrap()).collect()
    };
    for tag in &tags {
        assert_eq!(steps(tag), [2000, 4000, 6000], "{tag}");
    }
    let ret: Vec<f64> =
        scalars["eval/return"].as_array().unwrap().iter().map(|p| p[1].as_f64().unwrap()).collect();
    assert_eq!(ret, [0.25, 100.25, 200.25]);

    // The same rows are in the CSV files, header from the first row.
    let eval = std::fs::read_to_string(run.eval_csv()).unwrap();
    assert!(eval.starts_with("env_step,episode,return_mean,return_std\n2000,1,0.25,3\n"), "{eval}");
    let train = std::fs::read_to_string(run.train_csv()).unwrap();
    assert_eq!(
        train.lines().next().unwrap(),
        "env_step,update,q_loss,rank_pct_1e-2,active_codebook_pct,updates_per_s"
    );
}
