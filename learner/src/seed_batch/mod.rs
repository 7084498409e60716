//! Several seeds in one learner: `S` independent iQRL agents whose parameters are
//! stacked on a leading seed dimension, so that each layer of the update is one batched
//! product for all seeds instead of `S` small ones.
//!
//! The seeds stay independent: each has its own weights, optimiser moments, targets,
//! replay and sampling generator, and the losses of the seeds are summed before each
//! backward pass, which gives every seed exactly its own gradient (the seeds share no
//! parameter). Adam(W), the Polyak/EMA steps and FSQ are elementwise, so one step over
//! the stacked tensors is `S` separate steps; the gradient-norm clipping of Eq. (5)'s
//! optimiser is computed per seed.
//!
//! A [`SeedBatch`] is built from `S` ordinary [`Agent`]s ([`SeedBatch::from_agents`]:
//! each built with its own seed, so seed `k` starts exactly where a single-seed run with
//! seed `k` starts) and hands each seed's state back to its agent
//! ([`SeedBatch::write_back`]), so evaluation, checkpoints and exports stay the
//! single-seed code. [`SeedBatch::update_on`] is the update of `agent::fast` over the
//! seed dimension; `learner/tests/seed_batch.rs` checks that seed `k` of it takes the
//! same updates as agent `k` alone.
//!
//! Supported: the paper's configuration and its settings that do not change the
//! update's structure (sizes, n-step, gamma, signs, FSQ on or off, AdamW weight decay,
//! the critic target's rate, `td3.actor_q`, critic ensembles larger than the subset
//! drawn for each use, the stop-gradient target, the reward and projection heads,
//! precision) and plain TD3 without representation learning (`encoder.enabled = false`,
//! the paper's baseline: the encoder is the identity and step 1 does nothing). Refused
//! with an error naming the setting: CUDA graphs.

mod nets;
mod update;

use std::collections::HashMap;

use tch::{nn, Device, Tensor};

use iqrl_common::config::Config;
use iqrl_common::fsq::Fsq;
use iqrl_common::precision::{self, Compute};

use crate::agent::{Adam, Agent};
use crate::error::{LearnerError, Result};

pub use nets::stack_stores;
pub use update::SeedDraws;

/// The roles of [`Agent::stores`], in its order.
const ROLES: [&str; 6] =
    ["rep", "encoder_target", "actor", "actor_target", "critic", "critic_target"];

/// Tensors with their names, as [`Adam::state`] gives them.
type NamedTensors = Vec<(String, Tensor)>;

/// `S` agents trained by one batched update; see the module docs.
pub struct SeedBatch {
    cfg: Config,
    seeds: usize,
    device: Device,
    compute: Compute,
    /// Whether the update runs the CPU kernels (`system.fused_kernels`).
    kernels: bool,
    /// Stacked stores by role, in [`ROLES`] order.
    stores: Vec<nn::VarStore>,
    nets: update::Nets,
    /// `None` without representation learning.
    rep_opt: Option<Adam>,
    critic_opt: Adam,
    actor_opt: Adam,
    /// `gamma_rep^h`, `[H]`.
    rep_weights: Tensor,
    updates: u64,
}

/// Why `cfg` cannot be trained as a seed batch (`None`: it can).
pub fn unsupported(cfg: &Config) -> Option<String> {
    cfg.system.cuda_graphs.then(|| {
        "several seeds in one learner do not support system.cuda_graphs = true yet; \
         train them with `--set system.cuda_graphs=false`, or those seeds one by one"
            .to_string()
    })
}

impl SeedBatch {
    /// The seed batch of `agents` (each built for its own seed, the same config
    /// otherwise, nothing else differing), starting where they are: weights, targets,
    /// optimiser moments and update counts.
    pub fn from_agents(agents: &mut [&mut Agent]) -> Result<Self> {
        let first = agents.first().ok_or_else(|| bad("no agents to batch".into()))?;
        let cfg = first.config().clone();
        if let Some(why) = unsupported(&cfg) {
            return Err(bad(why));
        }
        let (device, dims, updates) = (first.device(), first.dims().clone(), first.updates());
        for a in agents.iter() {
            let mut c = a.config().clone();
            c.train.seed = cfg.train.seed;
            if c != cfg || a.updates() != updates || a.device() != device {
                return Err(bad(format!(
                    "the agent of seed {} differs from the first in more than its seed",
                    a.config().train.seed
                )));
            }
        }
        let stores: Vec<nn::VarStore> = (0..ROLES.len())
            .map(|r| {
                let members: Vec<&nn::VarStore> = agents.iter().map(|a| a.stores()[r].1).collect();
                let mut vs = stack_stores(&members, device);
                if ROLES[r].ends_with("_target") {
                    vs.freeze();
                }
                vs
            })
            .collect();
        let compute = precision::resolve(cfg.system.precision, device).0;
        let fsq = cfg.encoder.quantize.then(|| Fsq::new(&cfg.encoder.fsq_levels, device));
        let nets = update::Nets::new(&cfg, &dims, &stores, fsq, device);
        let e = &cfg.encoder;
        let mut me = Self {
            rep_opt: e.enabled.then(|| Adam::new(&stores[0], e.lr, e.weight_decay)),
            actor_opt: Adam::new(&stores[2], cfg.td3.lr, 0.0),
            critic_opt: Adam::new(&stores[4], cfg.td3.lr, 0.0),
            rep_weights: Tensor::from_slice(
                &(0..e.horizon).map(|h| e.gamma_rep.powi(h as i32) as f32).collect::<Vec<_>>(),
            )
            .to_device(device),
            compute,
            kernels: cfg.system.fused_kernels.resolve(compute),
            seeds: agents.len(),
            cfg,
            device,
            stores,
            nets,
            updates,
        };
        me.load_optimisers(agents)?;
        Ok(me)
    }

    /// Number of seeds `S`.
    pub fn seeds(&self) -> usize {
        self.seeds
    }

    /// Updates done so far (the same for every seed).
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The device of the stacked networks.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Copies seed `k`'s weights, targets, optimiser state and update count into
    /// `agent` (built for that seed), so that the single-seed code evaluates,
    /// checkpoints and exports it.
    pub fn write_back(&self, k: usize, agent: &mut Agent) -> Result<()> {
        let k = k as i64;
        tch::no_grad(|| {
            for (r, (_, dst)) in agent.stores().iter().enumerate() {
                let src = self.stores[r].variables();
                for (name, mut t) in dst.variables() {
                    t.copy_(&src[&name].get(k));
                }
            }
        });
        for (role, opt) in agent.optimisers_mut() {
            let (state, steps) = self.optimiser(role).state();
            let slice: HashMap<String, Tensor> =
                state.into_iter().map(|(n, t)| (n, t.get(k))).collect();
            opt.load_state(&slice, steps).map_err(bad)?;
        }
        agent.set_updates(self.updates);
        Ok(())
    }

    fn optimiser(&self, role: &str) -> &Adam {
        match role {
            "rep" => self.rep_opt.as_ref().expect("an agent with a representation optimiser"),
            "critic" => &self.critic_opt,
            _ => &self.actor_opt,
        }
    }

    /// Stacks the agents' optimiser moments into the batch's optimisers.
    fn load_optimisers(&mut self, agents: &mut [&mut Agent]) -> Result<()> {
        // Per role: every agent's named moments, and the step count.
        let mut per_role: HashMap<&'static str, (Vec<NamedTensors>, u64)> = HashMap::new();
        for a in agents.iter_mut() {
            for (role, opt) in a.optimisers_mut() {
                let (state, steps) = opt.state();
                let e = per_role.entry(role).or_insert_with(|| (Vec::new(), steps));
                e.0.push(state);
            }
        }
        for (role, (states, steps)) in per_role {
            let mut stacked = HashMap::new();
            for (i, (name, _)) in states[0].iter().enumerate() {
                let members: Vec<Tensor> = states.iter().map(|s| s[i].1.shallow_clone()).collect();
                stacked.insert(name.clone(), Tensor::stack(&members, 0));
            }
            let opt = match role {
                "rep" => self.rep_opt.as_mut().ok_or_else(|| {
                    bad("an agent has a representation optimiser the batch lacks".into())
                })?,
                "critic" => &mut self.critic_opt,
                _ => &mut self.actor_opt,
            };
            opt.load_state(&stacked, steps).map_err(bad)?;
        }
        Ok(())
    }
}

fn bad(msg: String) -> LearnerError {
    LearnerError::SeedBatch(msg)
}
