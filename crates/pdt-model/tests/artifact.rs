//! The policy artifact read from a real checkpoint file, and bad files refused with their path.

use std::path::Path;

use pdt_model::{Artifact, ArtifactError, Kind, RtgMode};

fn fixture() -> std::path::PathBuf {
    // Written by `pdt finetune` (tiny model, 3 steps) before the artifact moved into pdt-model.
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/finetune-v1.mpk")
}

#[test]
fn a_finetune_checkpoint_reads_as_a_policy_without_its_training_state() {
    let a = Artifact::read(&fixture()).unwrap();
    assert_eq!(
        (a.kind, a.state_dim, a.act_dim, a.max_ep_len),
        (Kind::Finetune, 11, 3, 1000)
    );
    assert_eq!(a.dataset.env, "hopper");
    assert_eq!(a.rtg_mode(), RtgMode::Visible);
    let bins = a.trained_rtg_head().unwrap();
    assert_eq!(bins.n, 8);
    let cfg = a.model_config();
    assert_eq!((cfg.context, cfg.embed_dim, cfg.n_layer), (5, 8, 1));
    assert_eq!(
        a.weights_sha256(),
        "81973f13f27767c406fbbf7acf6b1e3136c1961869f1b9cacd5a262da4e8f837"
    );
    let model = a
        .load_model(&burn::prelude::Device::flex(), &fixture())
        .unwrap();
    assert_eq!(pdt_model::weights_bytes(&model).unwrap(), a.weights);
}

#[test]
fn truncated_and_foreign_files_say_what_they_are() {
    let tmp = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture()).unwrap();
    let cut = tmp.path().join("cut.mpk");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = Artifact::read(&cut).unwrap_err();
    assert!(matches!(err, ArtifactError::NotACheckpoint { .. }), "{err}");
    assert!(
        err.to_string().contains("cut.mpk") && err.to_string().contains("truncated"),
        "{err}"
    );
    let json = tmp.path().join("notes.mpk");
    std::fs::write(&json, b"{\"format\": 1}").unwrap();
    assert!(
        Artifact::read(&json)
            .unwrap_err()
            .to_string()
            .contains("notes.mpk")
    );
    let missing = Artifact::read(&tmp.path().join("missing.mpk")).unwrap_err();
    assert!(matches!(missing, ArtifactError::Io { .. }), "{missing}");
}

#[test]
fn a_shape_no_model_can_have_is_refused_on_read() {
    // The fixture's artifact re-encoded with `max_ep_len` 0 (which would panic at the first
    // rollout step).
    let tmp = tempfile::tempdir().unwrap();
    let mut a: Artifact = Artifact::read(&fixture()).unwrap();
    a.max_ep_len = 0;
    let bad = tmp.path().join("bad.mpk");
    std::fs::write(&bad, rmp_serde::to_vec_named(&a).unwrap()).unwrap();
    let err = Artifact::read(&bad).unwrap_err().to_string();
    assert!(
        err.contains("bad.mpk") && err.contains("max_ep_len 0"),
        "{err}"
    );
}
