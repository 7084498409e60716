//! `iqrl plot` on two run directories (written by `RunDir` and `RunLogger`, the
//! trainer's own writers) draws PNG and SVG figures of the size asked for, and `iqrl
//! report --curves` records their curves in a CSV that `report` and `plot` read back.

use std::path::Path;
use std::process::Command;

use iqrl_common::{rundir::RunDir, Config};
use iqrl_learner::metrics::RunLogger;

/// A run of `seed` with eval and train rows every 2000 env steps up to 20000.
fn fake_run(parent: &Path, seed: u64) -> RunDir {
    let mut cfg = Config::default();
    cfg.train.seed = seed;
    let run = RunDir::create(&cfg, Some(&parent.join(format!("walker-walk-s{seed}")))).unwrap();
    let log = RunLogger::new(&run).unwrap();
    for i in 1..=10u64 {
        let x = i as f64;
        let ret = 30.0 * x + 10.0 * seed as f64;
        log.eval(i * 2000, &[("episode", x), ("return_mean", ret), ("return_std", 5.0)]).unwrap();
        log.train(
            i * 2000,
            &[
                ("update", 1000.0 * x),
                ("q_loss", 1.0 / x),
                ("rank_pct_1e-2", 90.0 - 2.0 * x),
                ("active_codebook_pct", 50.0 + x),
            ],
        )
        .unwrap();
    }
    run
}

/// Width and height from a PNG's IHDR chunk.
fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
    assert_eq!(&b[12..16], b"IHDR");
    let be = |o: usize| u32::from_be_bytes(b[o..o + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn plot_of_two_runs_writes_a_png_of_the_asked_size() {
    let tmp = tempfile::tempdir().unwrap();
    let a = fake_run(tmp.path(), 1);
    let b = fake_run(tmp.path(), 2);
    let out = tmp.path().join("fig.png");
    let reference = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/reference/peers.csv");
    let st = Command::new(env!("CARGO_BIN_EXE_iqrl"))
        .arg("plot")
        .args([a.root(), b.root()])
        .arg("--out")
        .arg(&out)
        .arg("--reference")
        .arg(&reference)
        .args(["--width", "900", "--height", "360"])
        .output()
        .unwrap();
    assert!(st.status.success(), "iqrl plot failed: {}", String::from_utf8_lossy(&st.stderr));
    assert_eq!(png_size(&out), (900, 360));
    let len = std::fs::metadata(&out).unwrap().len();
    assert!(len > 10_000, "a figure with curves and text is more than {len} bytes");

    // A second reference file adds its curves to the first's.
    let other = tmp.path().join("other.csv");
    std::fs::write(
        &other,
        "# another implementation\ntask,method,env_step,return_mean\n\
         walker-walk,Other code,4000,100\nwalker-walk,Other code,16000,400\n",
    )
    .unwrap();
    let svg = tmp.path().join("fig.svg");
    let st = Command::new(env!("CARGO_BIN_EXE_iqrl"))
        .arg("plot")
        .args([a.root(), b.root()])
        .arg("--out")
        .arg(&svg)
        .arg("--reference")
        .arg(&reference)
        .arg("--reference")
        .arg(&other)
        .args(["--width", "1200", "--height", "400"])
        .output()
        .unwrap();
    assert!(st.status.success(), "iqrl plot failed: {}", String::from_utf8_lossy(&st.stderr));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains(r#"width="1200""#) && text.contains(r#"height="400""#));
    for want in [
        "walker-walk: eval return",
        "environment steps",
        "iQRL (2 seeds)",
        "latent rank",
        "Other code (reference)",
    ] {
        assert!(text.contains(want), "the SVG has no text `{want}`");
    }
}

#[test]
fn plot_of_a_directory_that_is_not_a_run_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let st = Command::new(env!("CARGO_BIN_EXE_iqrl")).arg("plot").arg(tmp.path()).output().unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    let dir = tmp.path().display().to_string();
    assert!(err.contains(&format!("{dir} holds no run directory")), "{err}");
    assert!(err.contains("config.toml"), "what a run directory holds: {err}");
}

/// The cells of a `iqrl report` table row (all columns after the variant's label).
fn cells(table: &str, task: &str) -> Vec<String> {
    let row = table
        .lines()
        .find(|l| l.starts_with(&format!("| {task} |")) && !l.contains("(reference)"))
        .unwrap_or_else(|| panic!("no row of {task}:\n{table}"));
    row.split('|').map(|c| c.trim().to_string()).skip(3).collect()
}

fn iqrl(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_iqrl")).args(args).output().unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.success(), text(&out.stdout), text(&out.stderr))
}

#[test]
fn recorded_curves_report_and_plot_as_their_run_directories_do() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (fake_run(tmp.path(), 1), fake_run(tmp.path(), 2));
    let curves = tmp.path().join("curves.csv");
    let at = ["--at".as_ref(), "4000,11000,20000".as_ref()];
    let (ok, from_dirs, err) = iqrl(
        &[
            &["report".as_ref(), a.root().as_os_str(), b.root().as_os_str()][..],
            &at,
            &["--curves".as_ref(), curves.as_os_str()],
            &["--method".as_ref(), "ours test".as_ref(), "--note".as_ref(), "made here".as_ref()],
        ]
        .concat(),
    );
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&curves).unwrap();
    assert!(text.starts_with("# made here\n"), "{text}");
    assert!(text.contains("walker-walk,ours test,2,20000,"), "{text}");

    // The CSV alone gives the same cells: mean, interval and seed count of both seeds.
    let (ok, from_csv, err) =
        iqrl(&[&["report".as_ref(), "--reference".as_ref(), curves.as_os_str()][..], &at].concat());
    assert!(ok, "{err}");
    assert_eq!(cells(&from_csv, "walker-walk"), cells(&from_dirs, "walker-walk"));
    assert!(from_csv.contains("| walker-walk | ours test | 2 |"), "{from_csv}");
    let svg = tmp.path().join("recorded.svg");
    let (ok, _, err) = iqrl(&[
        "plot".as_ref(),
        "--reference".as_ref(),
        curves.as_os_str(),
        "--out".as_ref(),
        svg.as_os_str(),
    ]);
    assert!(ok, "{err}");
    let drawn = std::fs::read_to_string(&svg).unwrap();
    assert!(drawn.contains("ours test (2 seeds)") && drawn.contains("latent rank"), "{drawn}");

    // The same runs twice would count as four seeds: refused, naming the seed.
    let copy = tmp.path().join("copy.csv");
    std::fs::copy(&curves, &copy).unwrap();
    let (ok, _, err) = iqrl(&[
        "report".as_ref(),
        "--reference".as_ref(),
        curves.as_os_str(),
        "--reference".as_ref(),
        copy.as_os_str(),
    ]);
    assert!(!ok && err.contains("seed 1 of `ours test` on walker-walk is given twice"), "{err}");
    // Nothing to show at all is an error that says what to pass.
    let (ok, _, err) = iqrl(&["report".as_ref()]);
    assert!(!ok && err.contains("no runs to show"), "{err}");
}
