//! An append-only CSV file whose header is fixed by its first row.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{LearnerError, Result};

/// One CSV file of numeric rows, first column `env_step`.
#[derive(Debug)]
pub struct CsvLog {
    path: PathBuf,
    /// The header once known: read from an existing file, or taken from the first row.
    header: Option<Vec<String>>,
    out: BufWriter<File>,
}

impl CsvLog {
    /// Opens `path` for appending. An existing file (a resumed run) keeps its header and
    /// later rows must match it.
    pub fn open(path: &Path) -> Result<Self> {
        let header = match File::open(path) {
            Ok(f) => {
                let mut first = String::new();
                BufReader::new(f).read_line(&mut first).map_err(|e| io_err(path, e))?;
                let first = first.trim_end();
                (!first.is_empty()).then(|| first.split(',').map(str::to_string).collect())
            }
            Err(_) => None,
        };
        let file =
            OpenOptions::new().create(true).append(true).open(path).map_err(|e| io_err(path, e))?;
        Ok(Self { path: path.to_path_buf(), header, out: BufWriter::new(file) })
    }

    /// Appends the row `env_step, values...`; the first row also writes the header.
    /// Every row must have the same columns in the same order as the header.
    pub fn row(&mut self, env_step: u64, columns: &[(&str, f64)]) -> Result<()> {
        let names: Vec<&str> =
            std::iter::once("env_step").chain(columns.iter().map(|(n, _)| *n)).collect();
        match &self.header {
            Some(h) => {
                if h.len() != names.len() || h.iter().zip(&names).any(|(a, b)| a != b) {
                    return Err(LearnerError::Metrics(format!(
                        "{}: row columns [{}] differ from the header [{}]; a log's columns \
                         are fixed by its first row",
                        self.path.display(),
                        names.join(","),
                        h.join(",")
                    )));
                }
            }
            None => {
                for n in &names[1..] {
                    let bad =
                        n.is_empty() || *n == "env_step" || n.contains([',', '"', '\n', '\r', ' ']);
                    if bad {
                        return Err(LearnerError::Metrics(format!(
                            "{}: column name `{n}` is empty, repeats env_step or holds a \
                             comma, quote, space or newline",
                            self.path.display()
                        )));
                    }
                }
                writeln!(self.out, "{}", names.join(",")).map_err(|e| io_err(&self.path, e))?;
                self.header = Some(names.iter().map(|s| s.to_string()).collect());
            }
        }
        let mut line = env_step.to_string();
        for (_, v) in columns {
            line.push(',');
            line.push_str(&format_value(*v));
        }
        writeln!(self.out, "{line}").map_err(|e| io_err(&self.path, e))?;
        self.out.flush().map_err(|e| io_err(&self.path, e))
    }
}

/// Cuts the CSV file at `path` (if any) after its last row whose `env_step` is at most
/// `env_step`, in place: a resumed run drops the rows its killed predecessor wrote after
/// the checkpoint it resumes from, so that no row appears twice. Returns the rows dropped.
/// Rows are in `env_step` order; a torn last line (a kill mid-write) is dropped too.
pub fn truncate_after(path: &Path, env_step: u64) -> Result<usize> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(io_err(path, e)),
    };
    let mut keep = 0usize;
    let mut dropped = 0usize;
    for (i, line) in text.split_inclusive('\n').enumerate() {
        let whole = line.ends_with('\n');
        let step = line.split(',').next().and_then(|s| s.parse::<u64>().ok());
        let kept = whole && (i == 0 || step.is_some_and(|s| s <= env_step));
        if kept && dropped == 0 {
            keep += line.len();
        } else {
            dropped += 1;
        }
    }
    if dropped > 0 {
        let f = OpenOptions::new().write(true).open(path).map_err(|e| io_err(path, e))?;
        f.set_len(keep as u64).and_then(|_| f.sync_all()).map_err(|e| io_err(path, e))?;
    }
    Ok(dropped)
}

/// Whole numbers without a fraction, others in Rust's shortest round-trip form;
/// NaN and infinities as `nan`, `inf`, `-inf` (what pandas and numpy parse).
fn format_value(v: f64) -> String {
    if v.is_nan() {
        "nan".into()
    } else if v.is_infinite() {
        if v > 0.0 { "inf" } else { "-inf" }.into()
    } else if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

fn io_err(path: &Path, source: std::io::Error) -> LearnerError {
    LearnerError::Io { path: path.display().to_string(), source }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_from_first_row_and_mismatch_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("eval.csv");
        let mut log = CsvLog::open(&p).unwrap();
        log.row(2000, &[("episode", 1.0), ("return_mean", 12.5)]).unwrap();
        log.row(4000, &[("episode", 2.0), ("return_mean", f64::NAN)]).unwrap();
        let err = log.row(6000, &[("return_mean", 1.0)]).unwrap_err().to_string();
        assert!(err.contains("differ from the header"), "{err}");
        drop(log);
        // Re-opened (a resumed run): the header is kept, not written twice.
        let mut log = CsvLog::open(&p).unwrap();
        log.row(6000, &[("episode", 3.0), ("return_mean", 0.25)]).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text, "env_step,episode,return_mean\n2000,1,12.5\n4000,2,nan\n6000,3,0.25\n");
    }

    #[test]
    fn truncate_after_keeps_rows_up_to_the_step_and_drops_a_torn_line() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("eval.csv");
        assert_eq!(truncate_after(&p, 5).unwrap(), 0, "no file, nothing to do");
        std::fs::write(&p, "env_step,x\n1000,1\n2000,2\n2000,3\n3000,4\n40").unwrap();
        assert_eq!(truncate_after(&p, 2000).unwrap(), 2);
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "env_step,x\n1000,1\n2000,2\n2000,3\n");
        assert_eq!(truncate_after(&p, 9000).unwrap(), 0);
        let mut log = CsvLog::open(&p).unwrap();
        log.row(3000, &[("x", 5.0)]).unwrap();
        assert!(std::fs::read_to_string(&p).unwrap().ends_with("2000,3\n3000,5\n"));
    }
}
