use super::*;

fn set(s: &str) -> Override {
    s.parse().unwrap()
}

#[test]
fn defaults_are_table_2() {
    let c = Config::resolve(Some("walker-walk"), None, &[]).unwrap();
    assert_eq!(c.td3.batch_size, 256);
    assert_eq!(c.td3.buffer_size, 1_000_000);
    assert_eq!(c.encoder.latent_dim, 512);
    assert_eq!(c.encoder.fsq_levels, vec![8, 8]);
    assert_eq!(c.encoder.horizon, 5);
    assert_eq!(c.explore.decay_episodes, 50);
    assert_eq!(c.train.action_repeat, 2);
}

#[test]
fn dog_preset_has_latent_1024_and_n_step_3() {
    let c = Config::resolve(Some("dog-run"), None, &[]).unwrap();
    assert_eq!(c.encoder.latent_dim, 1024);
    assert_eq!(c.td3.n_step, 3);
    assert_eq!(c.explore.decay_episodes, 500);
}

#[test]
fn acrobot_preset_has_slow_encoder_tau() {
    let c = Config::resolve(Some("acrobot-swingup"), None, &[]).unwrap();
    assert_eq!(c.encoder.tau, 0.0005);
    assert_eq!(c.td3.n_step, 3);
    assert_eq!(c.explore.decay_episodes, 150);
}

#[test]
fn overrides_win_over_presets() {
    let c =
        Config::resolve(Some("dog-run"), None, &[set("encoder.latent_dim=256"), set("td3.lr=1")])
            .unwrap();
    assert_eq!(c.encoder.latent_dim, 256);
    assert_eq!(c.td3.lr, 1.0);
}

#[test]
fn batch_zero_names_the_key() {
    let e = Config::resolve(None, None, &[set("td3.batch_size=0")]).unwrap_err().to_string();
    assert!(e.contains("td3.batch_size"), "{e}");
}

#[test]
fn unknown_key_lists_allowed_keys() {
    let e = Config::resolve(None, None, &[set("td3.batchsize=3")]).unwrap_err().to_string();
    assert!(e.contains("td3.batchsize") && e.contains("batch_size"), "{e}");
    let e = Config::resolve(None, None, &[set("nope.x=3")]).unwrap_err().to_string();
    assert!(e.contains("nope") && e.contains("encoder"), "{e}");
}

#[test]
fn wrong_type_names_the_key() {
    let e = Config::resolve(None, None, &[set("td3.batch_size=\"big\"")]).unwrap_err().to_string();
    assert!(e.contains("td3.batch_size"), "{e}");
}

#[test]
fn fsq_level_below_two_is_refused() {
    let e =
        Config::resolve(None, None, &[set("encoder.fsq_levels=[8, 1]")]).unwrap_err().to_string();
    assert!(e.contains("encoder.fsq_levels"), "{e}");
}

#[test]
fn unknown_task_is_refused() {
    let e = Config::resolve(Some("walker-wlak"), None, &[]).unwrap_err().to_string();
    assert!(e.contains("walker-walk"), "{e}");
}

#[test]
fn distributed_section_defaults_and_checks() {
    let c = Config::resolve(None, None, &[set("distributed.tolerance_steps=100")]).unwrap();
    assert_eq!((c.distributed.tolerance_steps, c.distributed.publish_every_updates), (100, 100));
    let back = Config::from_toml_str(&c.to_toml_string()).unwrap();
    assert_eq!(back.distributed, c.distributed);
    let e = Config::resolve(None, None, &[set("distributed.window=0")]).unwrap_err();
    assert!(e.to_string().contains("distributed.window"), "{e}");
    for bad in [
        "distributed.max_envs_per_actor=65537",
        "distributed.max_chunk_steps=10",
        "distributed.max_abs_value=0.0",
        "distributed.max_message_bytes=0",
    ] {
        let e = Config::resolve(None, None, &[set(bad)]).unwrap_err().to_string();
        let key = bad.split('=').next().unwrap();
        assert!(e.contains(key), "{bad}: {e}");
    }
}

#[test]
fn custom_env_section_is_checked_and_kept() {
    let sets = [
        set("custom_env.obs_dim=3"),
        set("custom_env.action_low=[-1.0, -2]"),
        set("custom_env.action_high=[1.0, 2.0]"),
    ];
    let c = Config::resolve(Some("py:my_envs:make"), None, &sets).unwrap();
    assert_eq!((c.custom_env.obs_dim, c.custom_env.action_low[1]), (3, -2.0));
    assert_eq!(Config::from_toml_str(&c.to_toml_string()).unwrap(), c);
    let e = Config::resolve(Some("walker-walk"), None, &sets).unwrap_err().to_string();
    assert!(e.contains("custom_env") && e.contains("walker-walk"), "{e}");
    let mut bad = sets.to_vec();
    bad.push(set("custom_env.action_high=[1.0, -3.0]"));
    let e = Config::resolve(Some("py:m:f"), None, &bad).unwrap_err().to_string();
    assert!(e.contains("custom_env.action_low") && e.contains("dimension 1"), "{e}");
    bad.push(set("custom_env.action_high=[1.0]"));
    let e = Config::resolve(Some("py:m:f"), None, &bad).unwrap_err().to_string();
    assert!(e.contains("custom_env.action_high"), "{e}");
}

#[test]
fn file_then_overrides_round_trip() {
    let dir = std::env::temp_dir().join(format!("iqrl-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("c.toml");
    std::fs::write(&f, "[td3]\nbatch_size = 64\n[train]\ntask = \"cheetah-run\"\n").unwrap();
    let c = Config::resolve(None, Some(&f), &[set("train.seed=7")]).unwrap();
    assert_eq!((c.td3.batch_size, c.train.seed, c.train.task.as_str()), (64, 7, "cheetah-run"));
    let back = Config::from_toml_str(&c.to_toml_string()).unwrap();
    assert_eq!(back, c);
    std::fs::write(&f, "[td3]\nbatch = 64\n").unwrap();
    let e = Config::resolve(None, Some(&f), &[]).unwrap_err().to_string();
    assert!(e.contains("td3.batch"), "{e}");
}
