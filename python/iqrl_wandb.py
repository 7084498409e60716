"""Follows an iqrl run directory and logs it to Weights & Biases.

Why a separate program: the learner-only binary runs where there is no libpython, and
the W&B client is Python. So the run itself only writes its files (``config.toml``,
``eval.csv``, ``train.csv``, videos); this program reads them and logs them, either
started by ``iqrl train|local|learner --wandb`` as a child process or by hand:

    .venv/bin/python python/iqrl_wandb.py RUN_DIR           # follow until the run ends
    .venv/bin/python python/iqrl_wandb.py RUN_DIR --once    # a finished run, then exit

What it logs:
- ``config.toml`` as the run's config (nested: ``train.task``, ``td3.lr``, ...);
- every row of ``eval.csv`` and ``train.csv`` once, one scalar per column under the
  same tag as TensorBoard (the rule of ``iqrl_learner::metrics::tag_for``, ported in
  ``tag_for`` below), with ``env_step`` in the same row as the charts' x-axis
  (``define_metric``). W&B's own step counts the rows logged: the learner's evaluation
  rows arrive after training rows of later env steps, and W&B drops a row whose step
  goes back;
- each ``.mp4``/``.gif`` under the run directory (``iqrl eval --video``) as
  ``video/<name>``, again when the file changes.

Names: the W&B run is named after the run directory and grouped by task; a seed's run
``GROUP/s<seed>/`` of ``--seeds`` is named ``GROUP/s<seed>`` and grouped by ``GROUP``,
so W&B draws a group's seeds together.

Resuming: the W&B run id, the rows logged per file and the next W&B step live in
``RUN_DIR/wandb.json``. A resumed run (``iqrl train --resume``, ``iqrl learner
--resume``) continues the same W&B run (``resume="allow"``, same id) and logs only the
rows after those already logged. A resumed iqrl run cuts its CSV files back to its
checkpoint and writes the same rows again, so the row count is the right offset.
``RUN_DIR/wandb.lock`` keeps a second follower of the same run waiting.

Mode: ``WANDB_MODE`` when set; else ``online`` when an API key is found
(``WANDB_API_KEY``, or ``wandb login``'s netrc entry), else ``offline``. Offline runs go
to ``RUN_DIR/wandb/`` (or ``WANDB_DIR``); ``wandb sync RUN_DIR/wandb/offline-run-*``
uploads them later.

When it stops: ``--once`` after one pass; with ``--parent-pipe`` (how the binary starts
it) when its stdin closes, i.e. when the iqrl process ends, however it ends (a line
``exit N`` before that gives the exit code W&B records); otherwise when ``--pid`` has
exited, when the run's latest checkpoint has reached ``train.env_steps``, or on
SIGINT/SIGTERM (ignored with ``--parent-pipe``). Each way ends with a last pass over the
files.
"""

import argparse
import fcntl
import json
import os
import re
import secrets
import signal
import string
import sys
import threading
import tomllib
from pathlib import Path

# The ready line the binary waits for on stdout before it starts training.
READY = "IQRL_WANDB_READY"
VIDEO_EXTS = (".mp4", ".gif")
SKIP_DIRS = {"wandb", "checkpoints", "tb", "logs"}
REPR = ("rank_", "active_codebook", "codebook_", "latent_", "condition_number")
SYSTEM = ("replay_", "weights_", "actors_", "wall_")


def tag_for(kind, column):
    """The TensorBoard tag of a CSV column; kind is "eval" or "train"."""
    if "/" in column:
        return column
    if kind == "eval" and column == "return_mean":
        return "eval/return"
    if column.startswith(REPR):
        return f"repr/{column}"
    if column.endswith("_per_s") or column.startswith(SYSTEM):
        return f"system/{column}"
    return f"{kind}/{column}"


class Fatal(Exception):
    """An error that ends the program with a message and no traceback."""


def complete_rows(path):
    """(header, rows) of a CSV file: rows are the lines that end in a newline."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None, []
    lines = text.split("\n")[:-1]  # the part after the last newline is unfinished
    if not lines:
        return None, []
    return lines[0].split(","), lines[1:]


def logged_in(host):
    """Whether W&B credentials for `host` are at hand (no network)."""
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_IDENTITY_TOKEN_FILE"):
        return True
    try:
        from wandb.sdk.lib.wbauth import wbnetrc

        return bool(wbnetrc.read_netrc_auth(host=host))
    except Exception:  # another wandb layout: the netrc file itself
        import netrc
        from urllib.parse import urlparse

        try:
            path = os.environ.get("NETRC") or os.path.expanduser("~/.netrc")
            return netrc.netrc(path).authenticators(urlparse(host).hostname) is not None
        except (OSError, netrc.NetrcParseError):
            return False


class State:
    """``wandb.json``: the W&B run id, rows logged per file, next step, videos logged."""

    def __init__(self, path):
        self.path = path
        try:
            self.d = json.loads(path.read_text())
        except FileNotFoundError:
            alphabet = string.ascii_lowercase + string.digits
            self.d = {"id": "".join(secrets.choice(alphabet) for _ in range(8))}
        except json.JSONDecodeError as e:
            raise Fatal(f"{path} is not valid JSON ({e}); remove it to start a new W&B run")
        self.d.setdefault("rows", {})
        self.d.setdefault("step", 0)
        self.d.setdefault("env_step", 0)
        self.d.setdefault("videos", {})

    def save(self):
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.d, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, self.path)


class Follower:
    """One W&B run fed from one run directory."""

    def __init__(self, run_dir, state, wandb, run):
        self.dir, self.state, self.wandb, self.run = run_dir, state, wandb, run

    def new_rows(self, name, kind):
        """(env_step, file order, payload, file) of the rows not logged yet."""
        header, rows = complete_rows(self.dir / name)
        done = self.state.d["rows"].get(name, 0)
        out = []
        for i, line in enumerate(rows[done:], start=done):
            cells = line.split(",")
            if len(cells) != len(header):
                raise Fatal(f"{self.dir / name}: row {i + 1} has {len(cells)} cells, not "
                            f"{len(header)} as the header")
            env_step = int(cells[0])
            payload = {"env_step": env_step}
            for col, cell in zip(header[1:], cells[1:]):
                payload[tag_for(kind, col)] = float(cell)
            out.append((env_step, i, payload, name))
        return out

    def log(self, payload):
        self.run.log(payload, step=self.state.d["step"])
        self.state.d["step"] += 1

    def poll(self):
        """Logs what is new; returns the number of entries logged."""
        rows = self.new_rows("eval.csv", "eval") + self.new_rows("train.csv", "train")
        rows.sort(key=lambda r: (r[0], r[1]))
        for env_step, _, payload, name in rows:
            self.log(payload)
            self.state.d["rows"][name] = self.state.d["rows"].get(name, 0) + 1
            self.state.d["env_step"] = max(self.state.d["env_step"], env_step)
        n = len(rows) + self.videos()
        if n:
            self.state.save()
        return n

    def videos(self):
        n = 0
        for path in sorted(self.video_files()):
            rel = str(path.relative_to(self.dir))
            st = path.stat()
            stamp = f"{st.st_size}:{st.st_mtime_ns}"
            if st.st_size == 0 or self.state.d["videos"].get(rel) == stamp:
                continue
            key = "video/" + re.sub(r"[^A-Za-z0-9_.-]", "_", path.stem)
            video = self.wandb.Video(str(path), format=path.suffix[1:])
            self.log({"env_step": self.state.d["env_step"], key: video})
            self.state.d["videos"][rel] = stamp
            n += 1
        return n

    def video_files(self):
        for root, dirs, files in os.walk(self.dir):
            dirs[:] = [d for d in dirs if d not in SKIP_DIRS and not d.startswith(".")]
            for f in files:
                if f.endswith(VIDEO_EXTS):
                    yield Path(root) / f


def run_finished(run_dir, cfg):
    """Whether the run's latest checkpoint has reached its env-step budget."""
    try:
        name = (run_dir / "checkpoints" / "latest").read_text().strip()
        st = json.loads((run_dir / "checkpoints" / name / "state.json").read_text())
        return st["extra"]["env_step"] >= cfg["train"]["env_steps"]
    except (OSError, KeyError, TypeError, ValueError):
        return False


def pid_alive(pid):
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def parse_args(argv):
    p = argparse.ArgumentParser(prog="iqrl_wandb", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, help="a run directory written by iqrl")
    p.add_argument("--once", action="store_true", help="log what is there, then exit")
    p.add_argument("--every", type=float, default=5.0, help="seconds between passes")
    p.add_argument("--pid", type=int, help="stop once this process has exited")
    p.add_argument("--project", default=os.environ.get("WANDB_PROJECT", "iqrl"))
    p.add_argument("--entity", default=os.environ.get("WANDB_ENTITY"))
    p.add_argument("--parent-pipe", action="store_true",
                   help="stop when stdin closes (how `iqrl ... --wandb` runs it)")
    return p.parse_args(argv)



def seed_of_group(run_dir):
    """Whether ``run_dir`` is the run ``s<seed>/`` of a group of seeds (``--seeds``): the
    group's directory has no run of its own."""
    return re.fullmatch(r"s[0-9]+", run_dir.name) is not None and not (
        run_dir.parent / "config.toml").exists()

def main(argv):
    args = parse_args(argv)
    # The ready line goes to the real stdout; anything else printed goes to stderr.
    ready_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    run_dir = args.run_dir.resolve()
    cfg_path = run_dir / "config.toml"
    if not cfg_path.is_file():
        raise Fatal(f"{run_dir} has no config.toml: not a run directory written by iqrl")
    try:
        import wandb
    except ImportError as e:
        raise Fatal(f"the Python at {sys.executable} has no `wandb` package ({e}); install "
                    f"the project's requirements: {sys.executable} -m pip install -r "
                    "requirements.txt (scripts/setup does it)")

    stop = threading.Event()
    exit_code = [None]
    for sig in (signal.SIGINT, signal.SIGTERM):
        # Started by iqrl, the stop comes from the parent: a batch system signals every
        # process of a job, and the parent's last rows (its checkpoint on SIGTERM) come
        # after the signal.
        signal.signal(sig, signal.SIG_IGN if args.parent_pipe else lambda *_: stop.set())
    if args.parent_pipe:
        def watch_parent():
            for line in sys.stdin:
                if line.startswith("exit "):
                    exit_code[0] = int(line.split()[1])
            stop.set()
        threading.Thread(target=watch_parent, daemon=True).start()

    lock = open(run_dir / "wandb.lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"waiting for the other W&B follower of {run_dir} to finish", file=sys.stderr)
        fcntl.flock(lock, fcntl.LOCK_EX)
    state = State(run_dir / "wandb.json")
    state.save()

    host = os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai")
    mode = os.environ.get("WANDB_MODE") or ("online" if logged_in(host) else "offline")
    cfg = tomllib.loads(cfg_path.read_text())
    name, group = run_dir.name, cfg.get("train", {}).get("task")
    if seed_of_group(run_dir):
        # One seed of `--seeds`: the group's directory names the W&B group.
        name, group = f"{run_dir.parent.name}/{run_dir.name}", run_dir.parent.name
    run = wandb.init(
        project=args.project, entity=args.entity, id=state.d["id"], resume="allow",
        name=name, group=group, mode=mode,
        dir=os.environ.get("WANDB_DIR") or str(run_dir),
        settings=wandb.Settings(console="off", x_disable_stats=True, disable_git=True,
                                save_code=False, x_save_requirements=False))
    # A resumed run may have a larger budget; the stored config is the truth.
    run.config.update(cfg, allow_val_change=True)
    run.define_metric("env_step")
    run.define_metric("*", step_metric="env_step")
    state.d["step"] = max(state.d["step"], run.step)
    state.d["mode"] = mode
    state.save()
    print(f"{READY} mode={mode} id={state.d['id']} project={args.project}", file=ready_out,
          flush=True)
    ready_out.close()

    follower = Follower(run_dir, state, wandb, run)
    while True:
        follower.poll()
        if args.once or stop.is_set():
            break
        if not args.parent_pipe:
            if args.pid is not None and not pid_alive(args.pid):
                break
            if run_finished(run_dir, tomllib.loads(cfg_path.read_text())):
                break
        stop.wait(args.every)
    follower.poll()
    code = exit_code[0]
    if code is None:
        code = 1 if args.parent_pipe else 0
    run.finish(exit_code=code)
    print(f"W&B run {state.d['id']} ({mode}): {state.d['step']} steps logged", file=sys.stderr)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except Fatal as e:
        print(f"iqrl_wandb: {e}", file=sys.stderr)
        sys.exit(2)
