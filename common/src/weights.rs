//! The weight codec: named tensors as safetensors bytes, so that weights move between
//! processes (learner -> actors, checkpoints, export) by parameter name, never by order.
//!
//! Every tensor is sent as f32 on the host. Decoding into a `VarStore` checks that every
//! variable of the store is present with its shape; a missing or mis-shaped tensor is an
//! error naming it. Tensors in the bytes that the store does not have are ignored (an
//! actor's store holds only `encoder/...` and `actor/...`).

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::{nn, Kind, Tensor};

use crate::error::{CommonError, Result};

/// Encodes the variables of `vs` whose names start with one of `prefixes` (all of them
/// when `prefixes` is empty), e.g. `&["encoder", "actor"]`.
pub fn encode(vs: &nn::VarStore, prefixes: &[&str]) -> Result<Vec<u8>> {
    let vars = vs.variables();
    let chosen: Vec<(String, Tensor)> = vars
        .into_iter()
        .filter(|(name, _)| {
            prefixes.is_empty()
                || prefixes.iter().any(|p| name == p || name.starts_with(&format!("{p}.")))
        })
        .collect();
    encode_named(&chosen)
}

/// Encodes a list of named tensors (any device, any float kind; stored as f32).
pub fn encode_named(tensors: &[(String, Tensor)]) -> Result<Vec<u8>> {
    let mut bufs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let t = t.detach().to_device(tch::Device::Cpu).to_kind(Kind::Float).contiguous();
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let numel = t.numel();
        let mut data = vec![0f32; numel];
        t.f_copy_data(&mut data, numel)?;
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        bufs.push((name.clone(), shape, bytes));
    }
    let views: Vec<(String, TensorView<'_>)> = bufs
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| CommonError::Weights(format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<_>>()?;
    safetensors::tensor::serialize(views, None)
        .map_err(|e| CommonError::Weights(format!("cannot serialise: {e}")))
}

/// Decodes safetensors bytes into name -> host f32 tensor.
pub fn decode(bytes: &[u8]) -> Result<HashMap<String, Tensor>> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| CommonError::Weights(format!("not a safetensors buffer: {e}")))?;
    let mut out = HashMap::new();
    for (name, view) in st.iter() {
        if view.dtype() != Dtype::F32 {
            return Err(CommonError::Weights(format!(
                "tensor `{name}` is {:?}; only F32 is supported",
                view.dtype()
            )));
        }
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let floats: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(name.to_string(), Tensor::from_slice(&floats).view(shape.as_slice()));
    }
    Ok(out)
}

/// Copies every variable of `vs` from `bytes`, by name. A variable missing from the
/// bytes or with a different shape is an error naming it (and nothing is copied then).
pub fn decode_into(vs: &mut nn::VarStore, bytes: &[u8]) -> Result<()> {
    let decoded = decode(bytes)?;
    copy_into(vs, &decoded)
}

/// Copies every variable of `vs` from `tensors`, by name, after checking all of them.
pub fn copy_into(vs: &nn::VarStore, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let vars = vs.variables();
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in &names {
        let dst = &vars[*name];
        let src = tensors.get(*name).ok_or_else(|| {
            let mut have: Vec<&String> = tensors.keys().collect();
            have.sort();
            let have: Vec<&str> = have.iter().take(8).map(|s| s.as_str()).collect();
            CommonError::Weights(format!(
                "tensor `{name}` is missing from the weights (they hold {} tensors, e.g. {}); \
                 were they written by a run with the same network settings?",
                tensors.len(),
                have.join(", ")
            ))
        })?;
        if src.size() != dst.size() {
            return Err(CommonError::Weights(format!(
                "tensor `{name}` has shape {:?} in the weights but {:?} here; the network \
                 settings (latent_dim, fsq_levels, mlp_dims, task) differ",
                src.size(),
                dst.size()
            )));
        }
    }
    tch::no_grad(|| {
        for name in names {
            let mut dst = vars[name].shallow_clone();
            dst.copy_(&tensors[name]);
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store(dim: i64) -> nn::VarStore {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let p = vs.root();
        let _ = p.sub("encoder").randn_standard("w", &[dim, 3]);
        let _ = p.sub("actor").randn_standard("w", &[2]);
        let _ = p.sub("critic").randn_standard("w", &[4]);
        vs
    }

    #[test]
    fn round_trip_by_name_with_prefixes() {
        let a = store(5);
        let mut b = store(5);
        let bytes = encode(&a, &["encoder", "actor"]).unwrap();
        let names: Vec<String> = decode(&bytes).unwrap().into_keys().collect();
        assert_eq!(names.len(), 2, "{names:?}");
        // b has a critic that the bytes lack: decoding the full store names it.
        let e = decode_into(&mut b, &bytes).unwrap_err().to_string();
        assert!(e.contains("critic.w"), "{e}");
        let all = encode(&a, &[]).unwrap();
        decode_into(&mut b, &all).unwrap();
        for (name, t) in a.variables() {
            assert!(t.equal(&b.variables()[&name]), "{name}");
        }
    }

    #[test]
    fn mis_shaped_tensor_is_named() {
        let a = store(5);
        let mut b = store(6);
        let e = decode_into(&mut b, &encode(&a, &[]).unwrap()).unwrap_err().to_string();
        assert!(e.contains("encoder.w") && e.contains("[5, 3]"), "{e}");
    }
}
