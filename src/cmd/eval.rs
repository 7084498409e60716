//! `iqrl eval`: evaluate a checkpoint, optionally saving a video.
//!
//! Runs `--episodes` deterministic episodes (noise 0) of the run's task in lockstep,
//! seeded like the trainer's evaluator (`env_seed(run seed, EVAL_ACTOR_ID, i)`) and with
//! the trainer's evaluation routine ([`run_episodes`]), and prints the mean and
//! population std of the undiscounted return. `--video FILE`
//! renders episode 0 from camera 0 (a Gymnasium task's own default view) until it ends:
//! `.mp4` (H.264 through Debian's `ffmpeg`, raw RGB frames piped to it) or `.gif`
//! (encoded in-process, no external program).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{bail, Context};
use clap::Args;
use iqrl_actor::env::{Frame, VecEnv};
use iqrl_common::env::{env_seeds, mean_std, run_episodes, EVAL_ACTOR_ID};
use tch::Tensor;

use super::policy::LoadedPolicy;

/// Flags of this command.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The run directory.
    #[arg(value_name = "RUN_DIR")]
    run_dir: PathBuf,
    /// Which checkpoint (the N of checkpoints/ckpt-N, its update count); the latest when
    /// not given.
    #[arg(long, value_name = "N")]
    checkpoint: Option<u64>,
    /// Deterministic evaluation episodes.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Save episode 0 as a video: FILE.mp4 (needs ffmpeg) or FILE.gif.
    #[arg(long, value_name = "FILE")]
    video: Option<PathBuf>,
    /// Video frame size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "384x384", value_parser = parse_size)]
    video_size: (usize, usize),
    /// Video frames per second (one frame per agent step).
    #[arg(long, default_value_t = 30)]
    fps: u32,
    /// Refuse the run unless it is of this task.
    #[arg(long)]
    task: Option<String>,
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s.split_once('x').ok_or_else(|| format!("`{s}`: expected WIDTHxHEIGHT"))?;
    let p = |v: &str| v.parse::<usize>().ok().filter(|&n| n >= 16 && n % 2 == 0);
    match (p(w), p(h)) {
        (Some(w), Some(h)) => Ok((w, h)),
        _ => Err(format!("`{s}`: width and height must be even numbers of at least 16")),
    }
}

/// Runs the command.
pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let video = match &a.video {
        Some(p) => Some(VideoKind::of(p)?),
        None => None,
    };
    let loaded = LoadedPolicy::load(&a.run_dir, a.checkpoint, a.task.as_deref())?;
    crate::logfile::attach(&iqrl_common::rundir::RunDir::open(&a.run_dir)?.log_path("eval"))?;
    tracing::info!(checkpoint = %loaded.checkpoint.display(), episodes = a.episodes, "eval");
    let t = &loaded.cfg.train;
    let seeds = env_seeds(t.seed, EVAL_ACTOR_ID, a.episodes);
    let mut env = VecEnv::with_seeds(&t.task, &seeds, t.action_repeat)?;
    let (w, h) = a.video_size;
    let mut frames: Vec<Frame> = Vec::new();
    let mut done_0 = false;
    let od = loaded.spec.obs_dim as i64;
    let returns = run_episodes(
        &mut env,
        |obs| {
            let k = (obs.len() as i64) / od;
            let a_t = loaded.policy.act(&Tensor::from_slice(obs).view([k, od]), 0.0);
            Ok(Vec::try_from(a_t.flatten(0, -1))?)
        },
        |env, ended| {
            // Frames of episode 0 up to its last step; the others may run on after it.
            if video.is_some() && !done_0 {
                frames.push(env.render(0, h, w)?);
            }
            done_0 = ended[0];
            Ok(())
        },
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    let k = returns.len();
    let (mean, std) = mean_std(&returns);
    println!(
        "{}: return {mean:.1} +- {std:.1} (mean +- std over {k} episodes) at env step {} ({})",
        t.task,
        loaded.env_step,
        loaded.checkpoint.display()
    );
    tracing::info!(
        return_mean = mean,
        return_std = std,
        episodes = k,
        env_step = loaded.env_step,
        "eval done"
    );
    let per: Vec<String> = returns.iter().map(|r| format!("{r:.1}")).collect();
    println!("episode returns: {}", per.join(" "));
    if let (Some(kind), Some(path)) = (video, &a.video) {
        match kind {
            VideoKind::Mp4 => write_mp4(path, &frames, a.fps)?,
            VideoKind::Gif => write_gif(path, &frames, a.fps)?,
        }
        println!("wrote {} ({} frames, {w}x{h})", path.display(), frames.len());
    }
    Ok(())
}

#[derive(Debug, Clone, Copy)]
enum VideoKind {
    Mp4,
    Gif,
}

impl VideoKind {
    /// By extension; checks up front that ffmpeg exists for mp4, so a long evaluation
    /// does not end in an error.
    fn of(p: &Path) -> anyhow::Result<Self> {
        match p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("mp4") => {
                let ok = Command::new("ffmpeg")
                    .arg("-version")
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .status()
                    .is_ok_and(|s| s.success());
                if !ok {
                    bail!(
                        "--video {}: mp4 needs ffmpeg on PATH (Debian: apt-get install ffmpeg); \
                         or save a .gif, which needs nothing",
                        p.display()
                    );
                }
                Ok(Self::Mp4)
            }
            Some("gif") => Ok(Self::Gif),
            _ => bail!("--video {}: the file name must end in .mp4 or .gif", p.display()),
        }
    }
}

/// Pipes raw RGB frames into ffmpeg (H.264, yuv420p so every player opens it).
fn write_mp4(path: &Path, frames: &[Frame], fps: u32) -> anyhow::Result<()> {
    let (w, h) = (frames[0].width, frames[0].height);
    let mut child = Command::new("ffmpeg")
        .args(["-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24"])
        .args(["-s", &format!("{w}x{h}"), "-r", &fps.to_string(), "-i", "-"])
        .args(["-c:v", "libx264", "-pix_fmt", "yuv420p", "-movflags", "+faststart"])
        .arg(path)
        .stdin(Stdio::piped())
        .spawn()
        .context("starting ffmpeg")?;
    {
        let mut stdin = child.stdin.take().expect("piped stdin");
        for f in frames {
            stdin.write_all(&f.rgb).context("writing frames to ffmpeg")?;
        }
    }
    let status = child.wait()?;
    if !status.success() {
        bail!("ffmpeg failed ({status}) writing {}", path.display());
    }
    Ok(())
}

/// An animated GIF, colours quantised per frame.
fn write_gif(path: &Path, frames: &[Frame], fps: u32) -> anyhow::Result<()> {
    let (w, h) = (frames[0].width as u16, frames[0].height as u16);
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), w, h, &[])?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    let delay = (100.0 / fps.max(1) as f64).round() as u16;
    for f in frames {
        let mut g = gif::Frame::from_rgb_speed(w, h, &f.rgb, 10);
        g.delay = delay;
        enc.write_frame(&g)?;
    }
    Ok(())
}
