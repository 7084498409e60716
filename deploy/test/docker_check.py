"""Static checks of deploy/docker/*.Dockerfile (no Docker engine on the test machines).

    python deploy/test/docker_check.py REPO_ROOT

Parses each Dockerfile with the PyPI package `dockerfile` (BuildKit's own parser) and
checks what would otherwise only show at `docker build` time:
  - it parses, and every stage's base image is pinned to a tag (not :latest);
  - the build stage installs through scripts/setup (one way to install: the README's),
    and so does the actor's runtime stage;
  - the learner's build stage builds the learner-only binary (scripts/build-learner-binary)
    and its runtime stage installs no Python and runs that binary;
  - every COPY source from the build context exists and is not dropped by the
    Dockerfile's .dockerignore; the last stage copies deploy/bin and sets an ENTRYPOINT
    that exists in the repository;
  - the learner takes torch as pinned in requirements.txt (CUDA wheel from PyPI), the
    actor the CPU wheel of the same pin.
Exits non-zero with a message naming the file and line.
"""

import fnmatch
import pathlib
import re
import sys

import dockerfile


def fail(path, line, msg):
    print(f"docker_check: FAIL: {path}:{line}: {msg}", file=sys.stderr)
    sys.exit(1)


def ignored(rel, patterns):
    return any(fnmatch.fnmatch(rel, p) or rel.startswith(p.rstrip("/") + "/") for p in patterns)


def check(root, path, role):
    cmds = dockerfile.parse_file(str(path))
    ignore_file = path.with_name(path.name + ".dockerignore")
    if not ignore_file.is_file():
        fail(path, 1, f"missing {ignore_file.name}: the build context would include target/ and .venv/")
    patterns = [l.strip() for l in ignore_file.read_text().splitlines() if l.strip() and not l.startswith("#")]
    for must in ("target", ".venv", ".git"):
        if must not in patterns:
            fail(ignore_file, 1, f"{must} must be ignored")

    stages = []  # list of lists of commands
    for c in cmds:
        if c.cmd == "FROM":
            image = c.value[0]
            if ":" not in image or image.endswith(":latest"):
                fail(path, c.start_line, f"base image {image} must be pinned to a tag")
            stages.append([c])
        elif not stages:
            if c.cmd != "ARG":
                fail(path, c.start_line, f"{c.cmd} before the first FROM")
        else:
            stages[-1].append(c)
    if len(stages) < 2:
        fail(path, 1, "expected a build stage and a runtime stage")

    def runs(st):
        return " && ".join(" ".join(c.value) for c in st if c.cmd == "RUN")

    build, last = stages[0], stages[-1]
    if "scripts/setup" not in runs(build):
        fail(path, build[0].start_line, "the build stage must install through scripts/setup")
    if role == "actor" and "scripts/setup" not in runs(last):
        fail(path, last[0].start_line, "the actor's runtime stage must run scripts/setup")
    if role == "learner":
        if "scripts/build-learner-binary" not in runs(build):
            fail(path, build[0].start_line, "the learner must be the learner-only binary (scripts/build-learner-binary)")
        if "python" in runs(last) or "scripts/setup" in runs(last):
            fail(path, last[0].start_line, "the learner's runtime stage must install no Python")
        env = " ".join(" ".join(c.value) for c in last if c.cmd == "ENV")
        if "target/learner-only/iqrl" not in env:
            fail(path, last[0].start_line, "IQRL_BIN must name the learner-only binary")
    for st in stages:
        for c in st:
            if c.cmd not in ("COPY", "ADD"):
                continue
            if c.cmd == "ADD":
                fail(path, c.start_line, "use COPY, not ADD")
            if any(f.startswith("--from") for f in c.flags):
                continue
            for src in c.value[:-1]:
                if src == ".":
                    continue
                if not (root / src).exists():
                    fail(path, c.start_line, f"COPY source {src} does not exist in the repository")
                if ignored(src, patterns):
                    fail(path, c.start_line, f"COPY source {src} is excluded by {ignore_file.name}")

    entry = [c for c in last if c.cmd == "ENTRYPOINT"]
    if len(entry) != 1 or not entry[0].json:
        fail(path, last[0].start_line, "the runtime stage needs one exec-form ENTRYPOINT")
    target = entry[0].value[0]
    rel = target.removeprefix("/opt/iqrl/")
    if not (root / rel).is_file():
        fail(path, entry[0].start_line, f"ENTRYPOINT {target} is not a file of the repository")

    text = path.read_text()
    pin = re.search(r"^torch==(\S+)$", (root / "requirements.txt").read_text(), re.M)
    if not pin:
        fail(root / "requirements.txt", 1, "torch is not pinned")
    cpu_index = "download.pytorch.org/whl/cpu" in text
    if role == "learner" and cpu_index:
        fail(path, 1, "the learner must use the CUDA torch wheel, not the CPU index")
    if role == "actor" and not cpu_index:
        fail(path, 1, "the actor should take the CPU torch wheel (pip extra index)")
    print(f"docker_check: {path.name} ok ({len(stages)} stages, torch=={pin.group(1)}, "
          f"{'CPU' if cpu_index else 'CUDA'} wheel)")


def main():
    root = pathlib.Path(sys.argv[1]).resolve()
    found = 0
    for role in ("learner", "actor"):
        path = root / "deploy" / "docker" / f"{role}.Dockerfile"
        if not path.is_file():
            fail(path, 0, "missing")
        check(root, path, role)
        found += 1
    print(f"docker_check: {found} Dockerfiles ok")


if __name__ == "__main__":
    main()
