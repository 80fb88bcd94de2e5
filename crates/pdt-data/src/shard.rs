//! Trajectories and their MCAP shards: splitting a D4RL stream into trajectories, the
//! `pdt.trajectory.v1` message layout (docs/FORMAT.md), and writing / reading shards.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Cursor;

use rayon::prelude::*;

use crate::d4rl::Steps;
use crate::error::{ChunkFault, ShardError};
use crate::values::{DType, InfoColumn, Values};

/// The channel every trajectory message is written to.
pub const TOPIC: &str = "/trajectory";
/// Message encoding and schema name of a trajectory message.
pub const ENCODING: &str = "pdt.trajectory.v1";
/// Name of the attachment (in shard 0) that holds the `metadata/*` tree.
pub const METADATA_ATTACHMENT: &str = "d4rl_metadata.msgpack";
const MAGIC: &[u8; 4] = b"PDT1";
const FLAG_NEXT_OBS: u32 = 1;
const FLAG_TRUNCATED: u32 = 2;
/// Target size of one zstd chunk (SPEC.md §5): big enough to compress well, small enough
/// that reading one trajectory decompresses little.
const CHUNK_BYTES: u64 = 1 << 20;

/// How many shards convert writes, and opening decodes, at once: one per core, at most four,
/// so what either holds beyond the columns stays a few shards on any machine.
pub(crate) fn shards_in_flight() -> usize {
    rayon::current_num_threads().clamp(1, 4)
}

/// One trajectory's place in the stream of steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Span {
    pub start: usize,
    pub len: usize,
    /// The stream ended inside this trajectory: neither `terminals` nor `timeouts` is set on
    /// its last step.
    pub truncated: bool,
}

impl Span {
    pub fn range(&self) -> std::ops::Range<usize> {
        self.start..self.start + self.len
    }
}

/// Splits a stream where `terminals | timeouts` (SPEC.md §4). In maze2d's single stream the
/// timeouts mark goal changes, so each goal becomes a trajectory.
pub fn split_trajectories(terminals: &[bool], timeouts: &[bool]) -> Vec<Span> {
    let mut spans = Vec::new();
    let mut start = 0;
    for (i, (&term, &time)) in terminals.iter().zip(timeouts).enumerate() {
        if term || time {
            spans.push(Span {
                start,
                len: i + 1 - start,
                truncated: false,
            });
            start = i + 1;
        }
    }
    if start < terminals.len() {
        spans.push(Span {
            start,
            len: terminals.len() - start,
            truncated: true,
        });
    }
    spans
}

fn pad8(out: &mut Vec<u8>) {
    out.resize(out.len().next_multiple_of(8), 0);
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_f32s(out: &mut Vec<u8>, v: &[f32]) {
    out.reserve(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    pad8(out);
}

fn put_flags(out: &mut Vec<u8>, v: &[bool]) {
    out.extend(v.iter().map(|&b| u8::from(b)));
    pad8(out);
}

fn put_values(out: &mut Vec<u8>, v: &Values, range: std::ops::Range<usize>) {
    macro_rules! le {
        ($x:expr) => {
            for e in &$x[range] {
                out.extend_from_slice(&e.to_le_bytes());
            }
        };
    }
    match v {
        Values::F32(x) => le!(x),
        Values::F64(x) => le!(x),
        Values::I8(x) => le!(x),
        Values::I16(x) => le!(x),
        Values::I32(x) => le!(x),
        Values::I64(x) => le!(x),
        Values::U8(x) => le!(x),
        Values::U16(x) => le!(x),
        Values::U32(x) => le!(x),
        Values::U64(x) => le!(x),
        Values::Bool(x) => out.extend(x[range].iter().map(|&b| u8::from(b))),
        // Per-step infos are never strings: the reader refuses them.
        Values::Str(_) => {}
    }
    pad8(out);
}

/// Encodes `spans` as messages, in parallel, in order: how convert and the content check take
/// a window of trajectories at a time.
pub(crate) fn encode_trajectories(steps: &Steps, rewards: &[f32], spans: &[Span]) -> Vec<Vec<u8>> {
    spans
        .par_iter()
        .map(|&span| {
            let mut buf = Vec::new();
            encode_trajectory(steps, rewards, span, &mut buf);
            buf
        })
        .collect()
}

/// Encodes one trajectory as a `pdt.trajectory.v1` message.
pub fn encode_trajectory(steps: &Steps, rewards: &[f32], span: Span, out: &mut Vec<u8>) {
    let (o, a) = (steps.obs_dim, steps.act_dim);
    let r = span.range();
    out.clear();
    out.extend_from_slice(MAGIC);
    put_u32(out, 0); // header_len, patched below
    put_u32(out, span.len as u32);
    put_u32(out, o as u32);
    put_u32(out, a as u32);
    let mut flags = 0;
    if steps.next_observations.is_some() {
        flags |= FLAG_NEXT_OBS;
    }
    if span.truncated {
        flags |= FLAG_TRUNCATED;
    }
    put_u32(out, flags);
    put_u32(out, steps.infos.len() as u32);
    for info in &steps.infos {
        put_u32(out, info.name.len() as u32);
        out.extend_from_slice(info.name.as_bytes());
        out.push(info.values.dtype().code().unwrap_or(0));
        out.push(info.step_shape.len() as u8);
        for &d in &info.step_shape {
            put_u32(out, d);
        }
    }
    pad8(out);
    let header_len = out.len() as u32;
    out[4..8].copy_from_slice(&header_len.to_le_bytes());

    put_f32s(out, &steps.observations[r.start * o..r.end * o]);
    put_f32s(out, &steps.actions[r.start * a..r.end * a]);
    put_f32s(out, &rewards[r.clone()]);
    put_flags(out, &steps.terminals[r.clone()]);
    put_flags(out, &steps.timeouts[r.clone()]);
    if let Some(next) = &steps.next_observations {
        put_f32s(out, &next[r.start * o..r.end * o]);
    }
    for info in &steps.infos {
        let k = info.step_len();
        put_values(out, &info.values, r.start * k..r.end * k);
    }
}

/// Trajectories decoded from messages, appended column by column.
#[derive(Debug, Default)]
pub struct Decoded {
    pub steps: Steps,
    /// `None` when decoding for a reward-free dataset: rewards are skipped, never copied.
    pub rewards: Option<Vec<f32>>,
    /// `(length, truncated)` per trajectory, in order.
    pub trajectories: Vec<(usize, bool)>,
}

impl Decoded {
    pub fn new(with_rewards: bool) -> Self {
        Decoded {
            rewards: with_rewards.then(Vec::new),
            ..Decoded::default()
        }
    }

    /// Appends `other`; fails when the two disagree on dims or infos.
    pub fn append(&mut self, other: Decoded) -> Result<(), ShardError> {
        if other.trajectories.is_empty() {
            return Ok(());
        }
        if self.trajectories.is_empty() {
            let rewards = self.rewards.is_some();
            *self = other;
            if !rewards {
                self.rewards = None;
            }
            return Ok(());
        }
        let (s, o) = (&mut self.steps, other.steps);
        if s.obs_dim != o.obs_dim
            || s.act_dim != o.act_dim
            || s.next_observations.is_some() != o.next_observations.is_some()
            || s.infos.len() != o.infos.len()
        {
            return Err(ShardError::Layout);
        }
        s.observations.extend_from_slice(&o.observations);
        s.actions.extend_from_slice(&o.actions);
        s.terminals.extend_from_slice(&o.terminals);
        s.timeouts.extend_from_slice(&o.timeouts);
        if let (Some(a), Some(b)) = (&mut s.next_observations, &o.next_observations) {
            a.extend_from_slice(b);
        }
        for (a, b) in s.infos.iter_mut().zip(&o.infos) {
            if a.name != b.name || a.step_shape != b.step_shape || !a.values.extend_from(&b.values)
            {
                return Err(ShardError::Infos(a.name.clone()));
            }
        }
        if let (Some(a), Some(b)) = (&mut self.rewards, &other.rewards) {
            a.extend_from_slice(b);
        }
        self.trajectories.extend(other.trajectories);
        Ok(())
    }

    /// Makes room for `steps` steps in all, so appending the rest never moves a column: a
    /// column that moves is resident twice while it is copied. Best effort: a size that cannot
    /// be reserved (a corrupt manifest's) is grown into step by step instead.
    pub fn reserve_steps(&mut self, steps: usize) {
        let more = steps.saturating_sub(self.steps.len());
        let s = &mut self.steps;
        let _ = s.observations.try_reserve(more.saturating_mul(s.obs_dim));
        let _ = s.actions.try_reserve(more.saturating_mul(s.act_dim));
        let _ = s.terminals.try_reserve(more);
        let _ = s.timeouts.try_reserve(more);
        if let Some(next) = &mut s.next_observations {
            let _ = next.try_reserve(more.saturating_mul(s.obs_dim));
        }
        if let Some(rewards) = &mut self.rewards {
            let _ = rewards.try_reserve(more);
        }
    }

    /// Decodes one message and appends it.
    pub fn push_message(&mut self, msg: &[u8]) -> Result<(), ShardError> {
        let mut one = Decoded::new(self.rewards.is_some());
        decode_into(msg, &mut one)?;
        self.append(one)
    }
}

/// A bounds-checked reader over a message.
struct Bytes<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Bytes<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], ShardError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        let end = end.ok_or(ShardError::EndsEarly {
            needs: n,
            at: self.pos,
        })?;
        let out = &self.buf[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn u32(&mut self) -> Result<u32, ShardError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u8(&mut self) -> Result<u8, ShardError> {
        Ok(self.take(1)?[0])
    }

    /// A column of `n` elements of `size` bytes, then the padding to 8.
    fn column(&mut self, n: usize, size: usize) -> Result<&'a [u8], ShardError> {
        let bytes = n.checked_mul(size).ok_or(ShardError::ColumnOverflow)?;
        let col = self.take(bytes)?;
        self.take(self.pos.next_multiple_of(8) - self.pos)?;
        Ok(col)
    }

    fn f32s(&mut self, n: usize) -> Result<Vec<f32>, ShardError> {
        Ok(self
            .column(n, 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    fn flags(&mut self, n: usize) -> Result<Vec<bool>, ShardError> {
        Ok(self.column(n, 1)?.iter().map(|&b| b != 0).collect())
    }
}

macro_rules! from_le {
    ($bytes:expr, $t:ty) => {
        $bytes
            .chunks_exact(std::mem::size_of::<$t>())
            .map(|c| <$t>::from_le_bytes(c.try_into().expect("chunks_exact gives the size")))
            .collect()
    };
}

fn decode_values(dtype: DType, bytes: &[u8]) -> Values {
    match dtype {
        DType::F32 => Values::F32(from_le!(bytes, f32)),
        DType::F64 => Values::F64(from_le!(bytes, f64)),
        DType::I8 => Values::I8(from_le!(bytes, i8)),
        DType::I16 => Values::I16(from_le!(bytes, i16)),
        DType::I32 => Values::I32(from_le!(bytes, i32)),
        DType::I64 => Values::I64(from_le!(bytes, i64)),
        DType::U8 => Values::U8(bytes.to_vec()),
        DType::U16 => Values::U16(from_le!(bytes, u16)),
        DType::U32 => Values::U32(from_le!(bytes, u32)),
        DType::U64 => Values::U64(from_le!(bytes, u64)),
        DType::Bool => Values::Bool(bytes.iter().map(|&b| b != 0).collect()),
        DType::Str => Values::Str(Vec::new()),
    }
}

/// Decodes one message into an empty `Decoded`.
fn decode_into(msg: &[u8], out: &mut Decoded) -> Result<(), ShardError> {
    let mut b = Bytes { buf: msg, pos: 0 };
    if b.take(4)? != MAGIC {
        return Err(ShardError::BadMagic);
    }
    let header_len = b.u32()? as usize;
    let t = b.u32()? as usize;
    let o = b.u32()? as usize;
    let a = b.u32()? as usize;
    let flags = b.u32()?;
    let n_infos = b.u32()? as usize;
    let mut infos = Vec::with_capacity(n_infos.min(256));
    for _ in 0..n_infos {
        let name_len = b.u32()? as usize;
        let name = std::str::from_utf8(b.take(name_len)?)
            .map_err(|_| ShardError::InfoName)?
            .to_string();
        let code = b.u8()?;
        let dtype = DType::from_code(code).ok_or(ShardError::UnknownDtype(code))?;
        let ndim = b.u8()? as usize;
        let step_shape = (0..ndim).map(|_| b.u32()).collect::<Result<Vec<_>, _>>()?;
        infos.push((name, dtype, step_shape));
    }
    if header_len < b.pos || !header_len.is_multiple_of(8) {
        return Err(ShardError::HeaderLength(header_len));
    }
    b.pos = header_len;

    let s = &mut out.steps;
    s.obs_dim = o;
    s.act_dim = a;
    s.observations = b.f32s(t * o)?;
    s.actions = b.f32s(t * a)?;
    if let Some(r) = &mut out.rewards {
        *r = b.f32s(t)?;
    } else {
        b.column(t, 4)?;
    }
    s.terminals = b.flags(t)?;
    s.timeouts = b.flags(t)?;
    // A reward-free dataset hands out states and actions only: its next observations and infos
    // are skipped like its rewards (bounds still checked), which keeps pre-training lean.
    let lean = out.rewards.is_none();
    s.next_observations = match (flags & FLAG_NEXT_OBS != 0, lean) {
        (true, false) => Some(b.f32s(t * o)?),
        (true, true) => {
            b.column(t * o, 4)?;
            None
        }
        (false, _) => None,
    };
    for (name, dtype, step_shape) in infos {
        let per_step: usize = step_shape.iter().map(|&d| d as usize).product();
        let bytes = b.column(t * per_step, dtype.size())?;
        if !lean {
            s.infos.push(InfoColumn {
                name,
                step_shape,
                values: decode_values(dtype, bytes),
            });
        }
    }
    if b.pos != msg.len() {
        return Err(ShardError::Trailing(msg.len() - b.pos));
    }
    out.trajectories.push((t, flags & FLAG_TRUNCATED != 0));
    Ok(())
}

/// What a shard's `pdt.dataset` and `pdt.shard` metadata records say.
pub struct ShardHeader {
    pub dataset: BTreeMap<String, String>,
    pub shard: BTreeMap<String, String>,
    /// The msgpack metadata tree, attached to shard 0 only.
    pub attachment: Option<Vec<u8>>,
}

/// Writes one shard into memory: metadata records first (a metadata record written into an
/// empty chunk makes an index mcap readers reject, SPEC.md §5), then one message per
/// trajectory. `first` is the global index of the first trajectory.
pub fn write_shard(
    header: &ShardHeader,
    first: u64,
    messages: &[Vec<u8>],
) -> mcap::McapResult<Vec<u8>> {
    let opts = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(CHUNK_BYTES))
        .profile("")
        .library(format!("pdt {}", env!("CARGO_PKG_VERSION")));
    let mut w = opts.create(Cursor::new(Vec::new()))?;
    for (name, map) in [
        ("pdt.dataset", &header.dataset),
        ("pdt.shard", &header.shard),
    ] {
        w.write_metadata(&mcap::records::Metadata {
            name: name.into(),
            metadata: map.clone(),
        })?;
    }
    if let Some(data) = &header.attachment {
        w.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: METADATA_ATTACHMENT.into(),
            media_type: "application/msgpack".into(),
            data: Cow::Borrowed(data),
        })?;
    }
    let schema = w.add_schema(ENCODING, ENCODING, SCHEMA_TEXT.as_bytes())?;
    let channel = w.add_channel(schema, TOPIC, ENCODING, &BTreeMap::new())?;
    for (i, msg) in messages.iter().enumerate() {
        let t = first + i as u64;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: i as u32,
                log_time: t,
                publish_time: t,
            },
            msg,
        )?;
    }
    w.finish()?;
    Ok(w.into_inner().into_inner())
}

/// The schema record's data: the layout, for whoever opens a shard without our docs.
const SCHEMA_TEXT: &str = "pdt.trajectory.v1: little-endian; header = magic 'PDT1', u32 header_len, \
u32 T, u32 obs_dim, u32 act_dim, u32 flags (1 = next_observations, 2 = truncated), u32 n_infos, \
infos (u32 name_len, name, u8 dtype, u8 ndim, u32 dims[ndim]); then 8-byte aligned columns: \
observations f32[T*obs_dim], actions f32[T*act_dim], rewards f32[T], terminals u8[T], \
timeouts u8[T], next_observations f32[T*obs_dim] if flagged, infos. dtype codes: 0 f32, 1 f64, \
2 i8, 3 i16, 4 i32, 5 i64, 6 u8, 7 u16, 8 u32, 9 u64, 10 bool. See docs/FORMAT.md.";

/// A shard read back: its trajectories and, for shard 0, the metadata attachment.
pub struct ReadShard {
    pub decoded: Decoded,
    pub attachment: Option<Vec<u8>>,
    /// Global index of the first trajectory, from the first message's `log_time`.
    pub first: Option<u64>,
}

/// The largest chunk a shard may hold. pdt's are about [`CHUNK_BYTES`] (a chunk closes after
/// the first message past it).
const MAX_CHUNK_BYTES: u64 = 256 << 20;

/// Calls `each(log_time, data)` for every `/trajectory` message of the chunk `idx` points at.
///
/// pdt decodes its chunks itself rather than through `mcap`'s chunk reader, which allocates
/// whatever a record length inside a corrupt chunk claims: here every size is checked against
/// the bytes that are really there first, and the decompressed size against the chunk's index,
/// its header and [`MAX_CHUNK_BYTES`].
fn chunk_messages(
    buf: &[u8],
    summary: &mcap::Summary,
    idx: &mcap::records::ChunkIndex,
    mut each: impl FnMut(u64, &[u8]) -> Result<(), ShardError>,
) -> Result<(), ShardError> {
    use mcap::records::{Record, op};
    let at = idx.chunk_start_offset;
    let bad = |fault: ChunkFault| ShardError::Chunk { at, fault };
    let record = usize::try_from(at)
        .ok()
        .zip(usize::try_from(idx.chunk_length).ok())
        .and_then(|(from, len)| buf.get(from..from.checked_add(len)?))
        .filter(|r| r.len() >= 9 && r[0] == op::CHUNK)
        .ok_or_else(|| bad(ChunkFault::OutsideFile))?;
    let (header, data) = match mcap::parse_record(op::CHUNK, &record[9..]) {
        Ok(Record::Chunk { header, data }) => (header, data),
        Ok(_) => return Err(bad(ChunkFault::NotAChunk)),
        Err(e) => return Err(bad(ChunkFault::Parse(e))),
    };
    let size = header.uncompressed_size;
    if size != idx.uncompressed_size || size > MAX_CHUNK_BYTES {
        return Err(bad(ChunkFault::Size {
            size,
            index: idx.uncompressed_size,
            max: MAX_CHUNK_BYTES,
        }));
    }
    let content: std::borrow::Cow<[u8]> = match header.compression.as_str() {
        "" => data,
        "zstd" => zstd::bulk::decompress(&data, size as usize)
            .map_err(|e| bad(ChunkFault::Zstd(e)))?
            .into(),
        other => return Err(bad(ChunkFault::Compression(other.to_string()))),
    };
    if content.len() as u64 != size {
        return Err(bad(ChunkFault::Decompressed {
            got: content.len(),
            size,
        }));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&content) != header.uncompressed_crc {
        return Err(bad(ChunkFault::Crc));
    }
    let mut rest: &[u8] = &content;
    while !rest.is_empty() {
        let (opcode, len) = match rest {
            [opcode, len @ ..] if len.len() >= 8 => {
                let mut le = [0u8; 8];
                le.copy_from_slice(&len[..8]);
                (*opcode, u64::from_le_bytes(le))
            }
            _ => return Err(bad(ChunkFault::RecordCut)),
        };
        let body = usize::try_from(len)
            .ok()
            .and_then(|len| rest.get(9..9usize.checked_add(len)?))
            .ok_or_else(|| bad(ChunkFault::RecordOverrun(len)))?;
        rest = &rest[9 + body.len()..];
        if opcode != op::MESSAGE {
            continue;
        }
        let Ok(Record::Message { header, data }) = mcap::parse_record(opcode, body) else {
            return Err(bad(ChunkFault::Message));
        };
        let channel = summary
            .channels
            .get(&header.channel_id)
            .ok_or_else(|| bad(ChunkFault::UnknownChannel(header.channel_id)))?;
        if channel.topic == TOPIC {
            each(header.log_time, &data)?;
        }
    }
    Ok(())
}

/// The shard's two CRCs, which pdt's writer always sets, match its bytes: the data section's
/// (every chunk, the metadata attachment) and the summary's (the indexes). The MCAP reader
/// trusts the lengths it reads (a string's, a record's) and allocates them before it reads
/// the bytes, so a corrupt length must never reach it; a CRC that matches means the bytes are
/// the ones the writer wrote.
fn check_crcs(buf: &[u8]) -> Result<(), ShardError> {
    const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let n = buf.len();
    // magic | data section | DataEnd (opcode, length 4, crc) | summary | footer | magic
    if n < 2 * MCAP_MAGIC.len() + 29 || !buf.starts_with(MCAP_MAGIC) || !buf.ends_with(MCAP_MAGIC) {
        return Err(ShardError::NotWholeMcap);
    }
    let u64_at = |at: usize| {
        let mut le = [0u8; 8];
        le.copy_from_slice(&buf[at..at + 8]);
        u64::from_le_bytes(le)
    };
    let u32_at = |at: usize| {
        let mut le = [0u8; 4];
        le.copy_from_slice(&buf[at..at + 4]);
        u32::from_le_bytes(le)
    };
    let footer = n - MCAP_MAGIC.len() - 29;
    if buf[footer] != mcap::records::op::FOOTER || u64_at(footer + 1) != 20 {
        return Err(ShardError::NoFooter);
    }
    let summary_start = usize::try_from(u64_at(footer + 9))
        .ok()
        .filter(|&s| s >= MCAP_MAGIC.len() + 13 && s <= footer)
        .ok_or(ShardError::FooterOutside)?;
    let summary_crc = u32_at(footer + 25);
    if summary_crc == 0 || crc32fast::hash(&buf[summary_start..footer + 25]) != summary_crc {
        return Err(ShardError::SummaryCrc);
    }
    let data_end = summary_start - 13;
    if buf[data_end] != mcap::records::op::DATA_END || u64_at(data_end + 1) != 4 {
        return Err(ShardError::NoDataEnd);
    }
    let data_crc = u32_at(data_end + 9);
    if data_crc == 0 || crc32fast::hash(&buf[..data_end]) != data_crc {
        return Err(ShardError::DataCrc);
    }
    Ok(())
}

/// Reads a whole shard, decompressing its chunks on all cores.
pub fn read_shard(buf: &[u8], with_rewards: bool) -> Result<ReadShard, ShardError> {
    check_crcs(buf)?;
    let summary = mcap::Summary::read(buf)
        .map_err(ShardError::Mcap)?
        .ok_or(ShardError::NoSummary)?;
    let attachment = summary
        .attachment_indexes
        .iter()
        .find(|a| a.name == METADATA_ATTACHMENT)
        .map(|idx| mcap::read::attachment(buf, idx).map(|a| a.data.into_owned()))
        .transpose()
        .map_err(ShardError::Mcap)?;

    struct Part {
        decoded: Decoded,
        first: Option<u64>,
    }
    let parts: Vec<Part> = summary
        .chunk_indexes
        .par_iter()
        .map(|idx| {
            let mut part = Part {
                decoded: Decoded::new(with_rewards),
                first: None,
            };
            chunk_messages(buf, &summary, idx, |log_time, data| {
                part.first.get_or_insert(log_time);
                part.decoded.push_message(data)
            })?;
            Ok(part)
        })
        .collect::<Result<_, ShardError>>()?;

    let steps = parts.iter().map(|p| p.decoded.steps.len()).sum();
    let mut decoded = Decoded::new(with_rewards);
    let mut first = None;
    for part in parts {
        first = first.or(part.first);
        decoded.append(part.decoded)?;
        decoded.reserve_steps(steps);
    }
    Ok(ReadShard {
        decoded,
        attachment,
        first,
    })
}

/// The metadata records of a shard, by name.
#[cfg(test)]
pub fn read_shard_metadata(
    buf: &[u8],
) -> Result<BTreeMap<String, BTreeMap<String, String>>, ShardError> {
    let summary = mcap::Summary::read(buf)
        .map_err(ShardError::Mcap)?
        .ok_or(ShardError::NoSummary)?;
    summary
        .metadata_indexes
        .iter()
        .map(|idx| {
            mcap::read::metadata(buf, idx)
                .map(|m| (m.name, m.metadata))
                .map_err(ShardError::Mcap)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps(n: usize) -> (Steps, Vec<f32>) {
        let steps = Steps {
            obs_dim: 3,
            act_dim: 2,
            observations: (0..n * 3).map(|i| i as f32 * 0.5).collect(),
            actions: (0..n * 2).map(|i| -(i as f32)).collect(),
            terminals: (0..n).map(|i| i == 4).collect(),
            timeouts: (0..n).map(|i| i == 7).collect(),
            next_observations: Some((0..n * 3).map(|i| i as f32 + 0.25).collect()),
            infos: vec![
                InfoColumn {
                    name: "qpos".into(),
                    step_shape: vec![2],
                    values: Values::F32((0..n * 2).map(|i| i as f32 * 3.0).collect()),
                },
                InfoColumn {
                    name: "count".into(),
                    step_shape: vec![],
                    values: Values::I16((0..n).map(|i| i as i16 - 3).collect()),
                },
                InfoColumn {
                    name: "flag".into(),
                    step_shape: vec![],
                    values: Values::Bool((0..n).map(|i| i % 3 == 0).collect()),
                },
            ],
        };
        (steps, (0..n).map(|i| i as f32 * 10.0).collect())
    }

    #[test]
    fn split_cuts_after_every_flag_and_keeps_a_truncated_tail() {
        let (s, _) = steps(10);
        let spans = split_trajectories(&s.terminals, &s.timeouts);
        let want = [(0, 5, false), (5, 3, false), (8, 2, true)];
        let got: Vec<_> = spans
            .iter()
            .map(|s| (s.start, s.len, s.truncated))
            .collect();
        assert_eq!(got, want);
        // A stream whose last step is flagged has no truncated piece.
        assert_eq!(split_trajectories(&[false, true], &[false, false]).len(), 1);
    }

    #[test]
    fn messages_round_trip_every_column() {
        let (s, r) = steps(10);
        let spans = split_trajectories(&s.terminals, &s.timeouts);
        let mut decoded = Decoded::new(true);
        let mut buf = Vec::new();
        for span in &spans {
            encode_trajectory(&s, &r, *span, &mut buf);
            assert_eq!(buf.len() % 8, 0);
            decoded.push_message(&buf).unwrap();
        }
        assert_eq!(decoded.steps, s);
        assert_eq!(decoded.rewards.as_deref(), Some(&r[..]));
        assert_eq!(
            decoded.trajectories,
            vec![(5, false), (3, false), (2, true)]
        );
    }

    #[test]
    fn reward_free_decoding_never_holds_rewards() {
        let (s, r) = steps(10);
        let mut buf = Vec::new();
        encode_trajectory(
            &s,
            &r,
            Span {
                start: 0,
                len: 10,
                truncated: true,
            },
            &mut buf,
        );
        let mut decoded = Decoded::new(false);
        decoded.push_message(&buf).unwrap();
        assert!(decoded.rewards.is_none());
        assert_eq!(decoded.steps.actions, s.actions);
        // Reward-free decoding keeps states and actions only.
        assert!(s.next_observations.is_some() && !s.infos.is_empty());
        assert!(decoded.steps.next_observations.is_none() && decoded.steps.infos.is_empty());
    }

    #[test]
    fn truncated_or_foreign_messages_are_errors() {
        let (s, r) = steps(10);
        let mut buf = Vec::new();
        encode_trajectory(
            &s,
            &r,
            Span {
                start: 0,
                len: 10,
                truncated: false,
            },
            &mut buf,
        );
        for cut in [0, 3, 20, buf.len() / 2, buf.len() - 1] {
            let mut d = Decoded::new(true);
            assert!(d.push_message(&buf[..cut]).is_err(), "cut at {cut}");
        }
        let mut d = Decoded::new(true);
        assert!(d.push_message(b"not a trajectory at all").is_err());
    }

    #[test]
    fn shards_round_trip_through_mcap() {
        let (s, r) = steps(10);
        let spans = split_trajectories(&s.terminals, &s.timeouts);
        let messages: Vec<Vec<u8>> = spans
            .iter()
            .map(|span| {
                let mut b = Vec::new();
                encode_trajectory(&s, &r, *span, &mut b);
                b
            })
            .collect();
        let header = ShardHeader {
            dataset: BTreeMap::from([("env".into(), "hopper".into())]),
            shard: BTreeMap::from([("shard_index".into(), "0".into())]),
            attachment: Some(vec![1, 2, 3]),
        };
        let bytes = write_shard(&header, 7, &messages).unwrap();
        let back = read_shard(&bytes, true).unwrap();
        assert_eq!(back.decoded.steps, s);
        assert_eq!(back.first, Some(7));
        assert_eq!(back.attachment, Some(vec![1, 2, 3]));
        let meta = read_shard_metadata(&bytes).unwrap();
        assert_eq!(meta["pdt.dataset"]["env"], "hopper");
        assert!(read_shard(&bytes[..bytes.len() - 10], true).is_err());
    }
}
