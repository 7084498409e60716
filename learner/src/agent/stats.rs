//! What one update reports: device scalars, read only when logged.

use tch::{Device, Kind, Tensor};

/// Statistics of one update, as device scalars: reading them (see
/// [`UpdateStats::values`]) is the only synchronisation, done when logging.
#[derive(Debug)]
pub struct UpdateStats {
    /// Updates done so far, this one included.
    pub updates: u64,
    /// `L_rep` (Eq. 5, with the configured sign; 0 without representation learning).
    pub rep_loss: Tensor,
    /// Mean over the horizon of the (masked) cosine similarity between prediction and
    /// target, whatever the sign.
    pub rep_cosine: Tensor,
    /// `L_q` (Eq. 6).
    pub critic_loss: Tensor,
    /// `L_pi` (Eq. 7) when the actor was updated in this update.
    pub actor_loss: Option<Tensor>,
    /// Mean, std, min, max of `q_psi_k(z_t, a_t)` over critics and batch.
    pub q: [Tensor; 4],
    /// Mean TD target `y`.
    pub target_mean: Tensor,
    /// Gradient norm of encoder + dynamics before clipping.
    pub rep_grad_norm: Tensor,
    /// Gradient norm of the critics.
    pub critic_grad_norm: Tensor,
}

impl UpdateStats {
    /// Whether `L_rep` and the critic loss are finite (reads them: waits for the device).
    pub fn losses_finite(&self) -> bool {
        [&self.rep_loss, &self.critic_loss]
            .iter()
            .all(|t| f64::try_from(*t).is_ok_and(f64::is_finite))
    }

    /// The statistics of update number `updates` from its parts: `rep` = (`L_rep`, mean
    /// cosine, gradient norm), the critics' values `q: [E, B]` and the TD target `y: [B]`.
    pub(crate) fn of_update(
        updates: u64,
        rep: [Tensor; 3],
        critic_loss: Tensor,
        actor_loss: Option<Tensor>,
        q: &Tensor,
        y: &Tensor,
        critic_grad_norm: Tensor,
    ) -> Self {
        let [rep_loss, rep_cosine, rep_grad_norm] = rep;
        Self {
            updates,
            rep_loss,
            rep_cosine,
            critic_loss,
            actor_loss,
            q: [q.mean(Kind::Float), q.std(true), q.min(), q.max()],
            target_mean: y.mean(Kind::Float),
            rep_grad_norm,
            critic_grad_norm,
        }
    }

    /// These statistics, with `previous`'s `L_pi` where this update made no actor step:
    /// a row logged between actor steps (every eval row, and train rows at odd update
    /// counts) then shows the latest actor loss instead of NaN.
    pub fn carrying_actor_loss(mut self, previous: Option<&UpdateStats>) -> Self {
        if self.actor_loss.is_none() {
            self.actor_loss =
                previous.and_then(|p| p.actor_loss.as_ref()).map(Tensor::shallow_clone);
        }
        self
    }

    /// The same statistics tensors (no copy).
    pub fn shallow_clone(&self) -> Self {
        let c = |t: &Tensor| t.shallow_clone();
        Self {
            updates: self.updates,
            rep_loss: c(&self.rep_loss),
            rep_cosine: c(&self.rep_cosine),
            critic_loss: c(&self.critic_loss),
            actor_loss: self.actor_loss.as_ref().map(c),
            q: [c(&self.q[0]), c(&self.q[1]), c(&self.q[2]), c(&self.q[3])],
            target_mean: c(&self.target_mean),
            rep_grad_norm: c(&self.rep_grad_norm),
            critic_grad_norm: c(&self.critic_grad_norm),
        }
    }

    /// The names of [`Self::values`] with NaN (for rows written before any update).
    pub fn nan_values() -> Vec<(&'static str, f64)> {
        [
            "rep_loss",
            "rep_cosine",
            "critic_loss",
            "q_mean",
            "q_std",
            "q_min",
            "q_max",
            "target_mean",
            "rep_grad_norm",
            "critic_grad_norm",
            "actor_loss",
        ]
        .into_iter()
        .map(|n| (n, f64::NAN))
        .collect()
    }

    /// Named host values, read in one device-to-host copy (the one synchronisation).
    pub fn values(&self) -> Vec<(&'static str, f64)> {
        let nan = Tensor::full([], f64::NAN, (Kind::Float, self.rep_loss.device()));
        let scalars = [
            ("rep_loss", &self.rep_loss),
            ("rep_cosine", &self.rep_cosine),
            ("critic_loss", &self.critic_loss),
            ("q_mean", &self.q[0]),
            ("q_std", &self.q[1]),
            ("q_min", &self.q[2]),
            ("q_max", &self.q[3]),
            ("target_mean", &self.target_mean),
            ("rep_grad_norm", &self.rep_grad_norm),
            ("critic_grad_norm", &self.critic_grad_norm),
            ("actor_loss", self.actor_loss.as_ref().unwrap_or(&nan)),
        ];
        let all: Vec<Tensor> = scalars.iter().map(|(_, t)| t.to_kind(Kind::Float)).collect();
        let host = Vec::<f32>::try_from(Tensor::stack(&all, 0).to_device(Device::Cpu))
            .unwrap_or_else(|_| vec![f32::NAN; scalars.len()]);
        scalars.iter().zip(host).map(|((n, _), v)| (*n, v as f64)).collect()
    }
}
