//! `pdt eval --record`: every step of every episode as MCAP, JSON-encoded with JSON schemas, on
//! Foxglove-friendly topics (SPEC.md §5): `/joint_states` (qpos, qvel), `/observation`,
//! `/action`, `/reward`, `/return_to_go`. `log_time` is simulated time in nanoseconds, with
//! episode `e` starting at `e x 10^4` s so episodes never overlap on the timeline.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use serde_json::json;

use crate::error::{EvalError, Result};
use crate::rollout::StepRecord;

const EPISODE_OFFSET_NS: u64 = 10_000 * 1_000_000_000;

fn schema(fields: serde_json::Value) -> String {
    json!({
        "type": "object",
        "properties": fields,
    })
    .to_string()
}

fn number_array() -> serde_json::Value {
    json!({"type": "array", "items": {"type": "number"}})
}

/// Writes `steps` to `path` (a temporary name first, renamed when complete).
pub fn write_recording(path: &Path, env: &str, steps: &[StepRecord]) -> Result<()> {
    let err = |e: mcap::McapError| EvalError::Record {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    let stamp = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let common = |extra: serde_json::Value| {
        let mut m =
            json!({"timestamp": stamp, "episode": {"type": "integer"}, "t": {"type": "integer"}});
        if let (Some(m), Some(e)) = (m.as_object_mut(), extra.as_object()) {
            m.extend(e.clone());
        }
        m
    };
    let topics: [(&str, &str, serde_json::Value); 5] = [
        (
            "/joint_states",
            "pdt.JointState",
            common(json!({"position": number_array(), "velocity": number_array()})),
        ),
        (
            "/observation",
            "pdt.Observation",
            common(json!({"data": number_array()})),
        ),
        (
            "/action",
            "pdt.Action",
            common(json!({"data": number_array()})),
        ),
        (
            "/reward",
            "pdt.Reward",
            common(json!({"data": {"type": "number"}})),
        ),
        (
            "/return_to_go",
            "pdt.ReturnToGo",
            common(json!({"data": {"type": "number"}})),
        ),
    ];
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
        .library(format!("pdt {}", env!("CARGO_PKG_VERSION")))
        .create(Cursor::new(Vec::new()))
        .map_err(err)?;
    w.write_metadata(&mcap::records::Metadata {
        name: "pdt.rollout".into(),
        metadata: BTreeMap::from([("env".to_string(), env.to_string())]),
    })
    .map_err(err)?;
    let mut channels = Vec::new();
    for (topic, name, fields) in &topics {
        let s = w
            .add_schema(name, "jsonschema", schema(fields.clone()).as_bytes())
            .map_err(err)?;
        channels.push(
            w.add_channel(s, topic, "json", &BTreeMap::new())
                .map_err(err)?,
        );
    }
    let mut seq = 0u32;
    for st in steps {
        let ns = st.episode as u64 * EPISODE_OFFSET_NS + (st.time * 1e9).round() as u64;
        let head = json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000});
        let msgs = [
            json!({"timestamp": head, "episode": st.episode, "t": st.t, "position": st.qpos, "velocity": st.qvel}),
            json!({"timestamp": head, "episode": st.episode, "t": st.t, "data": st.obs}),
            json!({"timestamp": head, "episode": st.episode, "t": st.t, "data": st.action}),
            json!({"timestamp": head, "episode": st.episode, "t": st.t, "data": st.reward}),
            json!({"timestamp": head, "episode": st.episode, "t": st.t, "data": st.return_to_go}),
        ];
        for (channel, msg) in channels.iter().zip(msgs) {
            let body = msg.to_string();
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: *channel,
                    sequence: seq,
                    log_time: ns,
                    publish_time: ns,
                },
                body.as_bytes(),
            )
            .map_err(err)?;
            seq = seq.wrapping_add(1);
        }
    }
    w.finish().map_err(err)?;
    let bytes = w.into_inner().into_inner();
    pdt_data::write_atomic(path, &bytes)?;
    Ok(())
}
