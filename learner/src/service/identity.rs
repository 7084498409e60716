//! Actor identity: the secret registration hands each actor, and its check.
//!
//! A secret is the HMAC-SHA256 (truncated to 128 bits) of the actor's id and role under
//! a 256-bit key drawn from the operating system's CSPRNG when the run starts and kept
//! in the service state of every checkpoint. Deriving it, rather than storing one per
//! actor, lets a learner resumed from a checkpoint older than an actor's registration
//! still recognise that actor: a valid secret proves that this run handed out the id in
//! that role. Without the key a secret cannot be guessed (2^128 tries), so a client
//! holding only the bearer token cannot act for another actor or invent an id.

use ring::hmac;
use tonic::Status;

/// Bytes of a secret (128 bits).
pub const SECRET_BYTES: usize = 16;

/// Ids below this are handed out; above it a replay stream key (`id << 16 | env`)
/// would collide, and the counter could overflow.
pub const MAX_ACTOR_ID: u64 = 1 << 48;

/// The run's key, and what it derives and checks.
#[derive(Clone)]
pub struct ActorKeys {
    key: hmac::Key,
}

impl std::fmt::Debug for ActorKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ActorKeys(..)")
    }
}

impl ActorKeys {
    /// A new random key, as hex (what the service state keeps).
    pub fn generate_hex() -> String {
        let mut k = [0u8; 32];
        ring::rand::SecureRandom::fill(&ring::rand::SystemRandom::new(), &mut k)
            .expect("the operating system's random generator works");
        k.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The keys of a hex key from [`Self::generate_hex`].
    pub fn from_hex(hex: &str) -> crate::Result<Self> {
        let bytes: Option<Vec<u8>> = (0..hex.len())
            .step_by(2)
            .map(|i| hex.get(i..i + 2).and_then(|b| u8::from_str_radix(b, 16).ok()))
            .collect();
        match bytes {
            Some(b) if b.len() == 32 => Ok(Self { key: hmac::Key::new(hmac::HMAC_SHA256, &b) }),
            _ => Err(crate::LearnerError::Service(
                "actor_key in the service state is not 64 hex digits".into(),
            )),
        }
    }

    /// The secret of actor `id` in the eval (`eval`) or train role.
    pub fn secret(&self, id: u64, eval: bool) -> Vec<u8> {
        hmac::sign(&self.key, &message(id, eval)).as_ref()[..SECRET_BYTES].to_vec()
    }

    /// Refuses, with PERMISSION_DENIED, a call for actor `id` in that role that does not
    /// carry its secret; `what` names the call. The message never repeats the secret.
    pub fn check(&self, what: &str, id: u64, eval: bool, got: &[u8]) -> Result<(), Status> {
        let role = if eval { "eval" } else { "train" };
        self.check_roles(what, id, &[eval], &format!(" in the {role} role"), got)
    }

    /// As [`Self::check`], for a call that either role may make.
    pub fn check_any(&self, what: &str, id: u64, got: &[u8]) -> Result<(), Status> {
        self.check_roles(what, id, &[false, true], "", got)
    }

    fn check_roles(
        &self,
        what: &str,
        id: u64,
        roles: &[bool],
        role: &str,
        got: &[u8],
    ) -> Result<(), Status> {
        check_id(what, id)?;
        if got.is_empty() {
            return Err(Status::permission_denied(format!(
                "actor_secret: missing from {what} for actor_id {id}; send the secret that \
                 Register answered for it"
            )));
        }
        // Every role is compared, so the time taken does not tell which one matched.
        let ok = roles
            .iter()
            .fold(false, |ok, &eval| super::constant_time_eq(got, &self.secret(id, eval)) | ok);
        if !ok {
            return Err(Status::permission_denied(format!(
                "actor_secret: not the secret of actor_id {id}{role} ({what}); only the actor \
                 that registered the id may use it"
            )));
        }
        Ok(())
    }
}

/// Refuses ids this learner never hands out: 0 (unregistered) and `MAX_ACTOR_ID` on.
pub fn check_id(what: &str, id: u64) -> Result<(), Status> {
    if id == 0 || id >= MAX_ACTOR_ID {
        return Err(Status::permission_denied(format!(
            "actor_id: {id} is not an id this learner hands out ({what}); call Register \
             (with actor_id 0) first"
        )));
    }
    Ok(())
}

/// The replay stream of env `env` of actor `id`: distinct for every pair, as ids stay
/// below [`MAX_ACTOR_ID`] (2^48) and env indices below 2^16
/// (`distributed.max_envs_per_actor`).
pub fn stream_key(id: u64, env: u32) -> u64 {
    (id << 16) | u64::from(env)
}

fn message(id: u64, eval: bool) -> Vec<u8> {
    let mut m = b"iqrl actor v2 ".to_vec();
    m.push(u8::from(eval));
    m.extend_from_slice(&id.to_le_bytes());
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_differ_by_id_role_and_key_and_check() {
        let hex = ActorKeys::generate_hex();
        assert_eq!(hex.len(), 64);
        let k = ActorKeys::from_hex(&hex).unwrap();
        let other = ActorKeys::from_hex(&ActorKeys::generate_hex()).unwrap();
        let s = k.secret(3, false);
        assert_eq!(s.len(), SECRET_BYTES);
        assert_eq!(s, ActorKeys::from_hex(&hex).unwrap().secret(3, false), "same key, same");
        assert_ne!(s, k.secret(4, false));
        assert_ne!(s, k.secret(3, true));
        assert_ne!(s, other.secret(3, false));
        k.check("ingest", 3, false, &s).unwrap();
        for (id, eval, got) in
            [(3, true, s.clone()), (4, false, s.clone()), (3, false, Vec::new()), (0, false, s)]
        {
            let e = k.check("ingest", id, eval, &got).unwrap_err();
            assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
        }
        k.check_any("weights", 3, &k.secret(3, true)).unwrap();
        k.check_any("weights", 3, &k.secret(3, false)).unwrap();
        assert!(k.check_any("weights", 3, &k.secret(2, false)).is_err());
        assert!(ActorKeys::from_hex("abc").is_err());
        assert!(check_id("x", u64::MAX).is_err() && check_id("x", MAX_ACTOR_ID - 1).is_ok());
        assert_ne!(stream_key(MAX_ACTOR_ID - 1, 65535), stream_key(MAX_ACTOR_ID - 2, 65535));
    }
}
