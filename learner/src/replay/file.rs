//! The replay's file format (`iqrl-replay-1`, inside checkpoints): a JSON header line,
//! then the storage vectors, little-endian.

use super::{ReplayBuffer, Stream};

impl ReplayBuffer {
    /// Writes the whole buffer (little-endian, a JSON header line first).
    pub fn write_to(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        let streams: Vec<serde_json::Value> = self
            .streams
            .iter()
            .map(|(id, s)| {
                serde_json::json!({
                    "id": id, "current": s.current, "current_stamp": s.current_stamp,
                    "pending": s.pending.iter().map(|&(a, b)| [a as u64, b]).collect::<Vec<_>>(),
                })
            })
            .collect();
        let header = serde_json::json!({
            "format": "iqrl-replay-1", "obs_dim": self.obs_dim, "action_dim": self.action_dim,
            "capacity": self.capacity, "window": self.window, "written": self.written,
            "ready": self.ready, "transitions": self.transitions, "slots": self.flags.len(),
            "streams": streams,
        });
        writeln!(w, "{header}")?;
        for v in [&self.obs, &self.action, &self.reward] {
            for x in v.iter() {
                w.write_all(&x.to_le_bytes())?;
            }
        }
        w.write_all(&self.flags)?;
        for x in &self.next {
            w.write_all(&x.to_le_bytes())?;
        }
        for x in &self.stamp {
            w.write_all(&x.to_le_bytes())?;
        }
        Ok(())
    }

    /// Reads a buffer written by [`Self::write_to`].
    pub fn read_from(r: &mut impl std::io::BufRead) -> std::io::Result<Self> {
        let bad = |m: String| std::io::Error::new(std::io::ErrorKind::InvalidData, m);
        let mut line = String::new();
        r.read_line(&mut line)?;
        let h: serde_json::Value =
            serde_json::from_str(&line).map_err(|e| bad(format!("replay header: {e}")))?;
        if h["format"] != "iqrl-replay-1" {
            return Err(bad("not an iqrl replay file".into()));
        }
        let u = |k: &str| h[k].as_u64().ok_or_else(|| bad(format!("replay header lacks `{k}`")));
        let mut b = Self::new(
            u("capacity")? as usize,
            u("obs_dim")? as usize,
            u("action_dim")? as usize,
            u("window")? as usize,
        );
        let slots = u("slots")? as usize;
        let mut f32s = |n: usize| -> std::io::Result<Vec<f32>> {
            let mut buf = vec![0u8; n * 4];
            r.read_exact(&mut buf)?;
            Ok(buf.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
        };
        b.obs = f32s(slots * b.obs_dim)?;
        b.action = f32s(slots * b.action_dim)?;
        b.reward = f32s(slots)?;
        b.flags = vec![0u8; slots];
        r.read_exact(&mut b.flags)?;
        let mut buf = vec![0u8; slots * 4];
        r.read_exact(&mut buf)?;
        b.next =
            buf.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let mut buf = vec![0u8; slots * 8];
        r.read_exact(&mut buf)?;
        b.stamp = buf.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().unwrap())).collect();
        b.written = u("written")?;
        b.ready = u("ready")? as usize;
        b.transitions = u("transitions")? as usize;
        for s in h["streams"].as_array().cloned().unwrap_or_default() {
            let g =
                |k: &str| s[k].as_u64().ok_or_else(|| bad(format!("replay stream lacks `{k}`")));
            let pending = s["pending"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|p| Some((p[0].as_u64()? as usize, p[1].as_u64()?)))
                        .collect()
                })
                .unwrap_or_default();
            b.streams.insert(
                g("id")?,
                Stream {
                    current: g("current")? as usize,
                    current_stamp: g("current_stamp")?,
                    pending,
                },
            );
        }
        Ok(b)
    }
}
