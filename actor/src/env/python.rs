//! The embedded CPython interpreter: finding the project's virtual environment,
//! starting the interpreter once per process, importing the helper modules
//! (`dmc_helper.py` with dm_control, `env_helper.py` for Gymnasium and custom
//! environments, each on first use, both built on `batch_buffers.py`), and turning
//! Python exceptions into [`ActorError`]s.
//!
//! The interpreter does not see the venv by itself (it is libpython inside a Rust
//! binary, not `.venv/bin/python`), so start-up puts the venv's site-packages first on
//! `sys.path` and, as a venv with `include-system-site-packages = false` would, drops
//! the base interpreter's own site-packages. The venv is `IQRL_PYTHON_ENV` if set,
//! else the path baked in at build time (`IQRL_VENV_DIR`, set in .cargo/config.toml).

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use pyo3::prelude::*;
use pyo3::types::PyModule;

use crate::error::{ActorError, Result};

/// Source of the helper module that steps and flattens K dm_control environments per
/// call.
const HELPER_SRC: &str = include_str!("dmc_helper.py");
/// The same for Gymnasium and custom environments (imports gymnasium only when a `gym:`
/// task is loaded).
const ENV_HELPER_SRC: &str = include_str!("env_helper.py");
/// The buffers and resets both helpers' `Batch` share (module `iqrl_batch_buffers`,
/// imported at start-up so that either helper can import it).
const BATCH_BUFFERS_SRC: &str = include_str!("batch_buffers.py");

/// Start-up code: sys.path, MUJOCO_GL; run before dm_control is first imported.
const BOOTSTRAP: &str = r#"
import os, sys, site, glob
def iqrl_bootstrap(venv, mujoco_gl):
    pattern = os.path.join(venv, "lib", "python%d.%d" % sys.version_info[:2], "site-packages")
    found = glob.glob(pattern)
    if not found:
        raise ImportError("no %s in the Python environment %s" % (pattern, venv))
    cfg = os.path.join(venv, "pyvenv.cfg")
    system = False
    if os.path.exists(cfg):
        with open(cfg) as f:
            system = any(l.replace(" ", "").strip().lower() == "include-system-site-packages=true" for l in f)
    if not system:
        base = set(site.getsitepackages() + [site.getusersitepackages()])
        sys.path[:] = [p for p in sys.path if p not in base]
    before = list(sys.path)
    site.addsitedir(found[0])
    added = [p for p in sys.path if p not in before]
    sys.path[:] = added + before
    os.environ.setdefault("MUJOCO_GL", mujoco_gl)
    return os.environ["MUJOCO_GL"]
"#;

/// The started interpreter (`MUJOCO_GL` as set), once per process (an `Err` is kept and
/// repeated: a missing venv does not fix itself while the process runs).
static INTERPRETER: OnceLock<std::result::Result<String, String>> = OnceLock::new();
/// The dm_control helper module, imported once per process (so is an `Err`).
static HELPER: OnceLock<std::result::Result<Py<PyModule>, String>> = OnceLock::new();
/// The Gymnasium and custom environments' helper module, likewise.
static ENV_HELPER: OnceLock<std::result::Result<Py<PyModule>, String>> = OnceLock::new();

/// The Python environment to use: `IQRL_PYTHON_ENV`, else the build-time venv.
pub fn venv_dir() -> PathBuf {
    match std::env::var_os("IQRL_PYTHON_ENV") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(env!("IQRL_VENV_DIR")),
    }
}

/// `egl` where an NVIDIA GPU is visible, `osmesa` where the OSMesa library is
/// installed, else `disabled` (stepping works; rendering reports how to fix it).
fn default_mujoco_gl() -> &'static str {
    if Path::new("/dev/nvidia0").exists() || Path::new("/proc/driver/nvidia/version").exists() {
        return "egl";
    }
    let osmesa =
        ["/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib", "/usr/lib64"]
            .iter()
            .any(|d| {
                Path::new(d).join("libOSMesa.so.8").exists()
                    || Path::new(d).join("libOSMesa.so").exists()
            });
    if osmesa {
        "osmesa"
    } else {
        "disabled"
    }
}

fn setup_error(what: &str, venv: &Path, detail: &str) -> String {
    format!(
        "{what} (Python environment {}; run `scripts/setup` to create it, or set \
         IQRL_PYTHON_ENV to a venv with dm-control 1.0.52): {detail}",
        venv.display()
    )
}

/// Starts the interpreter with the venv on `sys.path`; returns `MUJOCO_GL`.
fn start() -> std::result::Result<String, String> {
    let venv = venv_dir();
    if !venv.join("pyvenv.cfg").exists() {
        return Err(setup_error("no Python environment found", &venv, "pyvenv.cfg is missing"));
    }
    Python::initialize();
    Python::attach(|py| {
        let boot =
            PyModule::from_code(py, &cstring(BOOTSTRAP), c"iqrl_bootstrap.py", c"iqrl_bootstrap")
                .map_err(|e| format_py_err(py, &e))?;
        let gl: String = boot
            .getattr("iqrl_bootstrap")
            .and_then(|f| f.call1((venv.to_string_lossy().as_ref(), default_mujoco_gl())))
            .and_then(|v| v.extract())
            .and_then(|gl: String| {
                // Registered in sys.modules, where the helpers' `import` finds it.
                PyModule::from_code(
                    py,
                    &cstring(BATCH_BUFFERS_SRC),
                    c"batch_buffers.py",
                    c"iqrl_batch_buffers",
                )?;
                Ok(gl)
            })
            .map_err(|e| {
                setup_error("cannot use the Python environment", &venv, &format_py_err(py, &e))
            })?;
        tracing::debug!(venv = %venv.display(), mujoco_gl = %gl, "embedded Python ready");
        Ok(gl)
    })
}

/// Imports one helper module (the interpreter started).
fn import_helper(
    gl: &str,
    src: &str,
    file: &std::ffi::CStr,
    name: &std::ffi::CStr,
    what: &str,
) -> std::result::Result<Py<PyModule>, String> {
    Python::attach(|py| {
        PyModule::from_code(py, &cstring(src), file, name).map(Bound::unbind).map_err(|e| {
            // MUJOCO_GL picks dm_control's OpenGL backend at import time, so a backend
            // whose libraries are missing fails the import itself.
            let what = format!("cannot import {what} with MUJOCO_GL={gl}");
            setup_error(&what, &venv_dir(), &format_py_err(py, &e))
        })
    })
}

fn interpreter() -> Result<&'static str> {
    INTERPRETER
        .get_or_init(start)
        .as_ref()
        .map(String::as_str)
        .map_err(|e| ActorError::PythonSetup(e.clone()))
}

fn cstring(s: &str) -> CString {
    CString::new(s).expect("embedded Python source has no NUL bytes")
}

/// Runs `f` with the GIL held and the dm_control helper module; starts the interpreter
/// on first use.
pub fn with_helper<R>(
    f: impl for<'py> FnOnce(Python<'py>, &Bound<'py, PyModule>) -> Result<R>,
) -> Result<R> {
    let gl = interpreter()?;
    let helper = HELPER
        .get_or_init(|| {
            import_helper(gl, HELPER_SRC, c"dmc_helper.py", c"iqrl_dmc_helper", "dm_control")
        })
        .as_ref()
        .map_err(|e| ActorError::PythonSetup(e.clone()))?;
    Python::attach(|py| f(py, helper.bind(py)))
}

/// Runs `f` with the GIL held and the helper module of Gymnasium and custom
/// environments; starts the interpreter on first use.
pub fn with_env_helper<R>(
    f: impl for<'py> FnOnce(Python<'py>, &Bound<'py, PyModule>) -> Result<R>,
) -> Result<R> {
    let gl = interpreter()?;
    let helper = ENV_HELPER
        .get_or_init(|| {
            import_helper(gl, ENV_HELPER_SRC, c"env_helper.py", c"iqrl_env_helper", "numpy")
        })
        .as_ref()
        .map_err(|e| ActorError::PythonSetup(e.clone()))?;
    Python::attach(|py| f(py, helper.bind(py)))
}

/// Runs `f` with the GIL held (the interpreter started).
pub fn with_gil<R>(f: impl for<'py> FnOnce(Python<'py>) -> Result<R>) -> Result<R> {
    interpreter()?;
    Python::attach(f)
}

/// The exception's type, message and, for errors from inside dm_control, the
/// innermost traceback lines.
pub fn format_py_err(py: Python<'_>, e: &PyErr) -> String {
    let mut msg = e.to_string();
    if let Some(tb) = e.traceback(py) {
        if let Ok(text) = pyo3::types::PyTracebackMethods::format(&tb) {
            let tail: Vec<&str> = text.lines().rev().take(4).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            msg = format!("{msg}\n{}", tail.join("\n"));
        }
    }
    msg
}

/// Wraps a Python exception raised while working on `task`.
pub fn py_err(py: Python<'_>, task: &str, e: PyErr) -> ActorError {
    ActorError::Python { task: task.to_string(), message: format_py_err(py, &e) }
}
