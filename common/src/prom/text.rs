//! The Prometheus text exposition format, version 0.0.4
//! (<https://prometheus.io/docs/instrumenting/exposition_formats/>): for each metric
//! family a `# HELP` and a `# TYPE` line, then its samples, `name{label="value"} number`.
//! Help text escapes `\` and newlines, label values also `"`; numbers are integers,
//! decimals, `NaN`, `+Inf` or `-Inf`. A histogram is its cumulative `_bucket{le=...}`
//! samples ending with `le="+Inf"`, then `_sum` and `_count`.
//!
//! [`Exposition`] writes that text from values read at the moment of a scrape; the
//! callers keep their counters where they always did and only [`Histogram`]s and
//! [`CodeCounts`] exist for metrics alone.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};

/// The `Content-Type` of the text [`Exposition`] writes.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// The type of a metric family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Only goes up (resets when the process restarts); names end in `_total`.
    Counter,
    /// Any value now.
    Gauge,
    /// Observations counted in buckets.
    Histogram,
}

impl Kind {
    fn word(self) -> &'static str {
        match self {
            Kind::Counter => "counter",
            Kind::Gauge => "gauge",
            Kind::Histogram => "histogram",
        }
    }
}

/// The text of one scrape, family by family.
#[derive(Debug, Default)]
pub struct Exposition {
    out: String,
}

impl Exposition {
    /// An empty exposition.
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts the family `name`: its `# HELP` and `# TYPE` lines. Its samples follow
    /// ([`Self::sample`]).
    pub fn header(&mut self, name: &str, help: &str, kind: Kind) -> &mut Self {
        debug_assert!(valid_name(name, true), "metric name {name}");
        let help = help.replace('\\', "\\\\").replace('\n', "\\n");
        let _ = writeln!(self.out, "# HELP {name} {help}");
        let _ = writeln!(self.out, "# TYPE {name} {}", kind.word());
        self
    }

    /// One sample of the family begun last: `name{labels} value`.
    pub fn sample(&mut self, name: &str, labels: &[(&str, &str)], value: f64) -> &mut Self {
        debug_assert!(valid_name(name, true), "metric name {name}");
        self.out.push_str(name);
        if !labels.is_empty() {
            self.out.push('{');
            for (i, (k, v)) in labels.iter().enumerate() {
                debug_assert!(valid_name(k, false) && !k.starts_with("__"), "label name {k}");
                if i > 0 {
                    self.out.push(',');
                }
                let v = v.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n");
                let _ = write!(self.out, "{k}=\"{v}\"");
            }
            self.out.push('}');
        }
        let _ = writeln!(self.out, " {}", number(value));
        self
    }

    /// A counter family with one sample.
    pub fn counter(&mut self, name: &str, help: &str, value: f64) -> &mut Self {
        debug_assert!(name.ends_with("_total"), "counter {name} must end in _total");
        self.header(name, help, Kind::Counter).sample(name, &[], value)
    }

    /// A gauge family with one sample.
    pub fn gauge(&mut self, name: &str, help: &str, value: f64) -> &mut Self {
        self.header(name, help, Kind::Gauge).sample(name, &[], value)
    }

    /// A counter family with one sample per gRPC status code counted (none before the
    /// first), labelled `code`, plus `labels` on each.
    pub fn code_counter(
        &mut self,
        name: &str,
        help: &str,
        labels: &[(&str, &str)],
        counts: &CodeCounts,
    ) -> &mut Self {
        self.header(name, help, Kind::Counter);
        for (code, n) in counts.nonzero() {
            let mut l = labels.to_vec();
            l.push(("code", code));
            self.sample(name, &l, n as f64);
        }
        self
    }

    /// A histogram family: cumulative buckets, `+Inf`, sum and count.
    pub fn histogram(&mut self, name: &str, help: &str, h: &Histogram) -> &mut Self {
        self.header(name, help, Kind::Histogram);
        let bucket = format!("{name}_bucket");
        let mut cumulative = 0u64;
        for (i, bound) in h.bounds.iter().enumerate() {
            cumulative += h.counts[i].load(Ordering::Relaxed);
            self.sample(&bucket, &[("le", &number(*bound))], cumulative as f64);
        }
        // The count is the buckets' sum, so that `+Inf` and `_count` always agree.
        cumulative += h.counts[h.bounds.len()].load(Ordering::Relaxed);
        self.sample(&bucket, &[("le", "+Inf")], cumulative as f64);
        self.sample(&format!("{name}_sum"), &[], h.sum());
        self.sample(&format!("{name}_count"), &[], cumulative as f64)
    }

    /// The text.
    pub fn finish(self) -> String {
        self.out
    }
}

/// A number as the format writes it.
pub fn number(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v.is_infinite() {
        if v > 0.0 { "+Inf" } else { "-Inf" }.into()
    } else if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

/// `[a-zA-Z_:][a-zA-Z0-9_:]*` for metric names, without `:` for label names.
fn valid_name(s: &str, colon: bool) -> bool {
    let ok = |c: char, first: bool| {
        c.is_ascii_alphabetic() || c == '_' || (colon && c == ':') || (!first && c.is_ascii_digit())
    };
    let mut cs = s.chars();
    cs.next().is_some_and(|c| ok(c, true)) && cs.all(|c| ok(c, false))
}

/// Observations in fixed buckets (each counts values up to its bound), their sum and
/// count; lock-free, so recording costs a few atomic adds.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    /// Per bucket, not cumulative; the last counts values above every bound.
    counts: Box<[AtomicU64]>,
    sum_bits: AtomicU64,
}

impl Histogram {
    /// Buckets with these upper bounds (finite, increasing).
    pub fn new(bounds: &'static [f64]) -> Self {
        assert!(bounds.windows(2).all(|w| w[0] < w[1]), "bounds must increase");
        assert!(bounds.iter().all(|b| b.is_finite()), "bounds must be finite");
        Self {
            bounds,
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            sum_bits: AtomicU64::new(0f64.to_bits()),
        }
    }

    /// Records `v` (NaN is ignored).
    pub fn observe(&self, v: f64) {
        if v.is_nan() {
            return;
        }
        let i = self.bounds.iter().position(|b| v <= *b).unwrap_or(self.bounds.len());
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        let mut cur = self.sum_bits.load(Ordering::Relaxed);
        loop {
            let new = (f64::from_bits(cur) + v).to_bits();
            match self.sum_bits.compare_exchange_weak(
                cur,
                new,
                Ordering::Relaxed,
                Ordering::Relaxed,
            ) {
                Ok(_) => break,
                Err(now) => cur = now,
            }
        }
    }

    /// Observations so far.
    pub fn count(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    /// Their sum.
    pub fn sum(&self) -> f64 {
        f64::from_bits(self.sum_bits.load(Ordering::Relaxed))
    }
}

/// A count per gRPC status code (a fixed set of 17, so a label of bounded cardinality).
#[derive(Debug, Default)]
pub struct CodeCounts([AtomicU64; 17]);

impl CodeCounts {
    /// Counts one `code`.
    pub fn add(&self, code: tonic::Code) {
        let i = (code as usize).min(16);
        self.0[i].fetch_add(1, Ordering::Relaxed);
    }

    /// The count of `code`.
    pub fn get(&self, code: tonic::Code) -> u64 {
        self.0[(code as usize).min(16)].load(Ordering::Relaxed)
    }

    /// `(code name, count)` of each code counted at least once.
    pub fn nonzero(&self) -> Vec<(&'static str, u64)> {
        (0..17)
            .map(|i| {
                (code_name(tonic::Code::from_i32(i as i32)), self.0[i].load(Ordering::Relaxed))
            })
            .filter(|(_, n)| *n > 0)
            .collect()
    }
}

/// A gRPC status code as a label value: `invalid_argument`, `unavailable`, ...
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "ok",
        Cancelled => "cancelled",
        Unknown => "unknown",
        InvalidArgument => "invalid_argument",
        DeadlineExceeded => "deadline_exceeded",
        NotFound => "not_found",
        AlreadyExists => "already_exists",
        PermissionDenied => "permission_denied",
        ResourceExhausted => "resource_exhausted",
        FailedPrecondition => "failed_precondition",
        Aborted => "aborted",
        OutOfRange => "out_of_range",
        Unimplemented => "unimplemented",
        Internal => "internal",
        Unavailable => "unavailable",
        DataLoss => "data_loss",
        Unauthenticated => "unauthenticated",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    static BOUNDS: [f64; 3] = [0.1, 1.0, 10.0];

    #[test]
    fn families_samples_and_escapes_are_written_as_the_format_says() {
        let h = Histogram::new(&BOUNDS);
        for v in [0.05, 0.1, 0.5, 3.0, 50.0, f64::NAN] {
            h.observe(v);
        }
        let codes = CodeCounts::default();
        codes.add(tonic::Code::InvalidArgument);
        codes.add(tonic::Code::InvalidArgument);
        codes.add(tonic::Code::Unavailable);
        let mut e = Exposition::new();
        e.counter("iqrl_x_total", "Things done.\nSecond line, a \\ too.", 42.0)
            .gauge("iqrl_y", "A ratio.", 0.25)
            .gauge("iqrl_z", "Not known yet.", f64::NAN)
            .header("iqrl_by_role", "Per role.", Kind::Gauge)
            .sample("iqrl_by_role", &[("role", "tr\"ain\\\n")], 3.0)
            .code_counter("iqrl_refused_total", "Refusals.", &[("stream", "ingest")], &codes)
            .histogram("iqrl_latency_seconds", "Latency.", &h);
        let text = e.finish();
        let want = "\
# HELP iqrl_x_total Things done.\\nSecond line, a \\\\ too.
# TYPE iqrl_x_total counter
iqrl_x_total 42
# HELP iqrl_y A ratio.
# TYPE iqrl_y gauge
iqrl_y 0.25
# HELP iqrl_z Not known yet.
# TYPE iqrl_z gauge
iqrl_z NaN
# HELP iqrl_by_role Per role.
# TYPE iqrl_by_role gauge
iqrl_by_role{role=\"tr\\\"ain\\\\\\n\"} 3
# HELP iqrl_refused_total Refusals.
# TYPE iqrl_refused_total counter
iqrl_refused_total{stream=\"ingest\",code=\"invalid_argument\"} 2
iqrl_refused_total{stream=\"ingest\",code=\"unavailable\"} 1
# HELP iqrl_latency_seconds Latency.
# TYPE iqrl_latency_seconds histogram
iqrl_latency_seconds_bucket{le=\"0.1\"} 2
iqrl_latency_seconds_bucket{le=\"1\"} 3
iqrl_latency_seconds_bucket{le=\"10\"} 4
iqrl_latency_seconds_bucket{le=\"+Inf\"} 5
iqrl_latency_seconds_sum 53.65
iqrl_latency_seconds_count 5
";
        assert_eq!(text, want);
    }

    #[test]
    fn numbers() {
        assert_eq!(number(0.0), "0");
        assert_eq!(number(-0.0), "0");
        assert_eq!(number(1e6), "1000000");
        assert_eq!(number(2.5e-4), "0.00025");
        assert_eq!(number(f64::INFINITY), "+Inf");
        assert_eq!(number(f64::NEG_INFINITY), "-Inf");
        assert_eq!(number(1e20), "100000000000000000000");
    }

    #[test]
    fn names() {
        assert!(valid_name("iqrl_a:b_1", true) && !valid_name("iqrl_a:b", false));
        assert!(!valid_name("1a", true) && !valid_name("", true) && !valid_name("a-b", true));
    }
}
