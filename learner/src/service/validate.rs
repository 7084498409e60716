//! Checks of what actors send, before anything is stored: a chunk is taken whole or
//! refused whole, and the refusal names the field (`segments[2].actions[7]`). Sizes
//! over a [`Limits`] bound are RESOURCE_EXHAUSTED, naming the field and the setting;
//! wrong values are INVALID_ARGUMENT. Refusals quote no input at length.

use iqrl_common::config::DistributedConfig;
use iqrl_common::proto::{RegisterRequest, TransitionChunk, PROTOCOL_VERSION};
use iqrl_common::TaskSpec;
use tonic::Status;

/// The bounds of what one request may hold (the `distributed.max_*` settings).
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Envs one actor may register.
    pub envs_per_actor: u32,
    /// Agent steps in one chunk.
    pub chunk_steps: u64,
    /// Segments in one chunk.
    pub chunk_segments: u64,
    /// Largest magnitude of an observation or reward.
    pub abs_value: f32,
    /// Returns in one evaluation report.
    pub eval_returns: u64,
    /// Bytes of one decoded message.
    pub message_bytes: usize,
    /// Bytes of one string.
    pub string_bytes: usize,
    /// An ingest stream without a chunk for this long is closed (`None`: never).
    pub idle_stream: Option<std::time::Duration>,
    /// Client connections held open at once.
    pub connections: usize,
    /// Concurrent streams on one connection.
    pub streams_per_connection: u32,
}

impl Limits {
    /// The limits of a `[distributed]` section.
    pub fn from_config(d: &DistributedConfig) -> Self {
        Self {
            envs_per_actor: d.max_envs_per_actor,
            chunk_steps: d.max_chunk_steps,
            chunk_segments: d.max_chunk_segments,
            abs_value: d.max_abs_value as f32,
            eval_returns: d.max_eval_returns,
            message_bytes: usize::try_from(d.max_message_bytes).unwrap_or(usize::MAX),
            string_bytes: usize::try_from(d.max_string_bytes).unwrap_or(usize::MAX),
            idle_stream: (d.idle_stream_timeout > 0)
                .then(|| std::time::Duration::from_secs(d.idle_stream_timeout)),
            connections: d.max_connections as usize,
            streams_per_connection: d.max_streams_per_connection,
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self::from_config(&DistributedConfig::default())
    }
}

/// RESOURCE_EXHAUSTED: `field` holds `got`, over the `limit` of setting `key`.
pub fn over(
    field: &str,
    got: impl std::fmt::Display,
    limit: impl std::fmt::Display,
    key: &str,
) -> Status {
    Status::resource_exhausted(format!(
        "{field}: {got} is over the limit of {limit} (distributed.{key})"
    ))
}

/// Refuses a registration that does not match the learner: an unknown protocol version
/// or another task is FAILED_PRECONDITION (the actor must be changed), wrong sizes are
/// INVALID_ARGUMENT, sizes over the limits RESOURCE_EXHAUSTED.
pub fn registration(
    req: &RegisterRequest,
    shape: &TaskSpec,
    limits: &Limits,
) -> Result<(), Status> {
    if req.task.len() > limits.string_bytes {
        return Err(over(
            "task",
            format!("{} bytes", req.task.len()),
            limits.string_bytes,
            "max_string_bytes",
        ));
    }
    if req.num_envs > limits.envs_per_actor {
        return Err(over("num_envs", req.num_envs, limits.envs_per_actor, "max_envs_per_actor"));
    }
    if req.next_seq == u64::MAX {
        return Err(Status::invalid_argument("next_seq: 2^64-1 leaves no sequence number to send"));
    }
    if req.protocol_version != PROTOCOL_VERSION {
        return Err(Status::failed_precondition(format!(
            "protocol_version: the learner speaks {PROTOCOL_VERSION}, the actor sent {}; \
             run an actor built from the same iqrl version",
            req.protocol_version
        )));
    }
    let same_task = iqrl_common::tasks::find(&req.task)
        .ok()
        .zip(iqrl_common::tasks::find(&shape.task).ok())
        .is_some_and(|(a, b)| a.name == b.name);
    if !same_task {
        return Err(Status::failed_precondition(format!(
            "task: the learner trains `{}`, the actor runs `{}`",
            shape.task, req.task
        )));
    }
    if req.action_repeat != shape.action_repeat {
        return Err(Status::failed_precondition(format!(
            "action_repeat: the learner uses {}, the actor {}",
            shape.action_repeat, req.action_repeat
        )));
    }
    for (field, got, want) in [
        ("obs_dim", req.obs_dim as usize, shape.obs_dim),
        ("action_dim", req.action_dim as usize, shape.action_dim),
    ] {
        if got != want {
            return Err(Status::invalid_argument(format!(
                "{field}: the learner's task `{}` has {want}, the actor sent {got}",
                shape.task
            )));
        }
    }
    if req.num_envs == 0 {
        return Err(Status::invalid_argument("num_envs: must be at least 1"));
    }
    Ok(())
}

/// Checks every number of a chunk: its size against `limits` first (before anything
/// is read), then lengths, finiteness and magnitudes, action bounds, no empty segment,
/// and that an episode end is the last step of its segment. `num_envs` bounds
/// `env_index`.
pub fn chunk(
    c: &TransitionChunk,
    shape: &TaskSpec,
    num_envs: usize,
    limits: &Limits,
) -> Result<(), Status> {
    let bad = |msg: String| Err(Status::invalid_argument(msg));
    if c.seq == u64::MAX {
        return bad("seq: 2^64-1 is past the last sequence number".into());
    }
    let segments = c.segments.len() as u64;
    if segments > limits.chunk_segments {
        return Err(over("segments", segments, limits.chunk_segments, "max_chunk_segments"));
    }
    let steps: u64 = c.segments.iter().map(|s| s.rewards.len() as u64).sum();
    if steps > limits.chunk_steps {
        return Err(over(
            "segments",
            format!("{steps} steps"),
            limits.chunk_steps,
            "max_chunk_steps",
        ));
    }
    let (od, ad) = (shape.obs_dim, shape.action_dim);
    for (i, s) in c.segments.iter().enumerate() {
        let at = |field: &str| format!("segments[{i}].{field}");
        if s.rewards.is_empty() {
            return bad(format!(
                "{}: empty; a segment holds at least one step (start an episode with the \
                 segment of its first step)",
                at("rewards")
            ));
        }
        if s.env_index as usize >= num_envs {
            return bad(format!(
                "{}: {} but the actor registered {num_envs} envs",
                at("env_index"),
                s.env_index
            ));
        }
        if !s.reset_obs.is_empty() && s.reset_obs.len() != od {
            return bad(format!(
                "{}: length {} but the task's obs_dim is {od}",
                at("reset_obs"),
                s.reset_obs.len()
            ));
        }
        let n = s.rewards.len();
        for (field, len, want) in [
            ("actions", s.actions.len(), n * ad),
            ("next_obs", s.next_obs.len(), n * od),
            ("terminated", s.terminated.len(), n),
            ("truncated", s.truncated.len(), n),
        ] {
            if len != want {
                return bad(format!(
                    "{}: length {len} but {n} steps need {want} (obs_dim {od}, action_dim {ad})",
                    at(field)
                ));
            }
        }
        for (field, xs) in [
            ("reset_obs", &s.reset_obs),
            ("actions", &s.actions),
            ("rewards", &s.rewards),
            ("next_obs", &s.next_obs),
        ] {
            if let Some(j) = xs.iter().position(|x| !x.is_finite()) {
                return bad(format!("{}[{j}]: {} is not a finite number", at(field), xs[j]));
            }
        }
        let m = limits.abs_value;
        for (field, xs) in
            [("reset_obs", &s.reset_obs), ("rewards", &s.rewards), ("next_obs", &s.next_obs)]
        {
            if let Some(j) = xs.iter().position(|x| x.abs() > m) {
                return bad(format!(
                    "{}[{j}]: {:e} is larger in magnitude than {m:e} (distributed.max_abs_value)",
                    at(field),
                    xs[j]
                ));
            }
        }
        for (j, &a) in s.actions.iter().enumerate() {
            let k = j % ad;
            let (lo, hi) = (shape.action_low[k], shape.action_high[k]);
            if a < lo || a > hi {
                return bad(format!(
                    "{}[{j}]: {a} is outside the bounds [{lo}, {hi}] of action dimension {k}",
                    at("actions")
                ));
            }
        }
        if let Some(j) = (0..n.saturating_sub(1)).find(|&j| s.terminated[j] || s.truncated[j]) {
            return bad(format!(
                "{}[{j}]: the episode ends before the segment's last step; \
                 start the next episode in a new segment with reset_obs",
                at("terminated")
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use iqrl_common::proto::EnvSegment;

    /// cartpole-balance's name and bounds with a 2-number observation.
    fn shape() -> TaskSpec {
        let layout = vec![("position".to_string(), vec![2])];
        TaskSpec::from_layout("cartpole-balance", layout, (vec![-1.0], vec![1.0]), Some(1000), 2)
            .unwrap()
    }

    fn good() -> TransitionChunk {
        TransitionChunk {
            actor_id: 1,
            seq: 0,
            weights_version: 0,
            actor_secret: Vec::new(),
            segments: vec![EnvSegment {
                env_index: 0,
                reset_obs: vec![0.0, 1.0],
                actions: vec![0.5, -1.0],
                rewards: vec![1.0, 0.0],
                next_obs: vec![0.0; 4],
                terminated: vec![false, false],
                truncated: vec![false, true],
            }],
        }
    }

    #[test]
    fn good_chunk_passes() {
        chunk(&good(), &shape(), 1, &Limits::default()).unwrap();
    }

    /// A way to spoil a good segment, and the field the refusal must name.
    type Fault = (Box<dyn Fn(&mut EnvSegment)>, &'static str);

    #[test]
    fn each_fault_names_its_field() {
        let cases: Vec<Fault> = vec![
            (Box::new(|s| s.next_obs.push(0.0)), "segments[0].next_obs"),
            (Box::new(|s| s.reset_obs = vec![0.0; 3]), "segments[0].reset_obs"),
            (Box::new(|s| s.rewards[1] = f32::NAN), "segments[0].rewards[1]"),
            (Box::new(|s| s.next_obs[2] = f32::INFINITY), "segments[0].next_obs[2]"),
            (Box::new(|s| s.actions[0] = 1.5), "segments[0].actions[0]"),
            (Box::new(|s| s.env_index = 3), "segments[0].env_index"),
            (Box::new(|s| s.terminated[0] = true), "segments[0].terminated[0]"),
            (Box::new(|s| s.rewards[1] = 2e6), "segments[0].rewards[1]"),
            (Box::new(|s| s.reset_obs[0] = -1e7), "segments[0].reset_obs[0]"),
            (
                Box::new(|s| {
                    (s.actions, s.rewards, s.next_obs) = Default::default();
                    (s.terminated, s.truncated) = Default::default();
                }),
                "segments[0].rewards: empty",
            ),
        ];
        for (break_it, field) in cases {
            let mut c = good();
            break_it(&mut c.segments[0]);
            let e = chunk(&c, &shape(), 1, &Limits::default()).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().starts_with(field), "{field}: {}", e.message());
        }
    }

    #[test]
    fn sizes_over_the_limits_are_resource_exhausted() {
        let limits = Limits { chunk_steps: 3, chunk_segments: 1, ..Limits::default() };
        let mut c = good();
        c.segments.push(c.segments[0].clone());
        let e = chunk(&c, &shape(), 1, &limits).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("max_chunk_segments"), "{}", e.message());
        let limits = Limits { chunk_segments: 2, ..limits };
        let e = chunk(&c, &shape(), 1, &limits).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().starts_with("segments: 4 steps"), "{}", e.message());
    }

    #[test]
    fn registration_codes() {
        let ok = RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            task: "cartpole-balance".into(),
            obs_dim: 2,
            action_dim: 1,
            action_repeat: 2,
            num_envs: 1,
            ..Default::default()
        };
        let l = Limits::default();
        registration(&ok, &shape(), &l).unwrap();
        let e = registration(&RegisterRequest { protocol_version: 9, ..ok.clone() }, &shape(), &l);
        assert_eq!(e.unwrap_err().code(), tonic::Code::FailedPrecondition);
        let e = registration(&RegisterRequest { obs_dim: 5, ..ok.clone() }, &shape(), &l);
        let e = e.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("obs_dim"), "{}", e.message());
        let e = registration(&RegisterRequest { num_envs: 1025, ..ok.clone() }, &shape(), &l);
        let e = e.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("max_envs_per_actor"), "{}", e.message());
        let long = "x".repeat(1 << 20);
        let e = registration(&RegisterRequest { task: long, ..ok.clone() }, &shape(), &l);
        let e = e.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().len() < 200, "the refusal does not echo the input");
        let e = registration(&RegisterRequest { task: "walker-walk".into(), ..ok }, &shape(), &l);
        assert_eq!(e.unwrap_err().code(), tonic::Code::FailedPrecondition);
    }
}
