//! MCAP reader: a linear scan of the records (chunked or not, zstd / lz4 / none, summary or not),
//! framed here so that every error names its byte offset and a truncated file still yields all
//! complete records before the damage. Record parsing is the `mcap` crate's. The bytes come
//! from mapped windows of the file (`super::mapped`), or from buffered reads when it cannot be
//! mapped.

use super::{Format, LogReader, ReadEnd, Sink, SourceChannel};
use mcap::records::Record;
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

/// Largest record or decompressed chunk accepted; a length above it is corruption or a bomb.
const MAX_RECORD: u64 = 1 << 30;

pub struct McapReader;

struct State {
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, u32>,
    next_channel: u32,
}

fn note_record(rec: Record<'_>, st: &mut State, sink: &mut dyn Sink) -> Result<(), String> {
    match rec {
        Record::Schema { header, data } => {
            st.schemas
                .insert(header.id, (header.name, header.encoding, data.into_owned()));
        }
        Record::Channel(c) => {
            if st.channels.contains_key(&c.id) {
                return Ok(());
            }
            let (ty, schema_encoding, schema) = st
                .schemas
                .get(&c.schema_id)
                .cloned()
                .unwrap_or_else(|| (String::new(), String::new(), Vec::new()));
            let id = st.next_channel;
            st.next_channel += 1;
            st.channels.insert(c.id, id);
            sink.channel(
                id,
                SourceChannel {
                    topic: c.topic,
                    ty,
                    message_encoding: c.message_encoding,
                    schema_encoding,
                    schema,
                    source_id: c.id as u32,
                },
            );
        }
        Record::Message { header, data } => match st.channels.get(&header.channel_id) {
            Some(&id) => sink.message(
                id,
                header.sequence,
                header.log_time as i64,
                header.publish_time as i64,
                &data,
            ),
            None => return Err(format!("message on unknown channel {}", header.channel_id)),
        },
        Record::Metadata(m) => sink.metadata(&m.name, &m.metadata),
        Record::Header(h) => sink.profile(&h.profile),
        _ => {}
    }
    Ok(())
}

/// Decompresses a chunk into `out` (cleared first): the header's uncompressed size (itself
/// bounded) bounds the output, so a decompression bomb stops there.
fn decompress(
    zstd_ctx: &mut Option<zstd::bulk::Decompressor<'static>>,
    compression: &str,
    data: &[u8],
    size: u64,
    out: &mut Vec<u8>,
) -> Result<(), String> {
    if size > MAX_RECORD {
        return Err(format!(
            "chunk claims {size} uncompressed bytes, over the {MAX_RECORD} limit"
        ));
    }
    out.clear();
    out.reserve_exact(size as usize);
    match compression {
        "" => out.extend_from_slice(data),
        "zstd" => {
            // One context for the whole file, and straight into `out`: no stream buffers.
            let ctx = match zstd_ctx {
                Some(c) => c,
                None => {
                    zstd_ctx.insert(zstd::bulk::Decompressor::new().map_err(|e| e.to_string())?)
                }
            };
            // Writes into the reserved capacity only, so a frame larger than the header says
            // fails here rather than allocating.
            ctx.decompress_to_buffer(data, out)
                .map_err(|e| format!("zstd: {e}"))?;
        }
        "lz4" => {
            let mut d = lz4_flex::frame::FrameDecoder::new(data);
            (&mut d)
                .take(size + 1)
                .read_to_end(out)
                .map_err(|e| format!("lz4: {e}"))?;
        }
        other => return Err(format!("unsupported chunk compression {other:?}")),
    }
    if out.len() as u64 != size {
        return Err(format!(
            "chunk decompressed to {} bytes, header says {size}",
            out.len()
        ));
    }
    Ok(())
}

/// Walks the records of `buf` (the inside of a chunk).
fn walk_chunk(buf: &[u8], st: &mut State, sink: &mut dyn Sink) -> Result<(), String> {
    let mut pos = 0usize;
    while pos < buf.len() {
        if buf.len() - pos < 9 {
            return Err(format!("chunk record header cut at {pos}"));
        }
        let op = buf[pos];
        let len = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().map_err(|_| "header")?);
        let start = pos + 9;
        let end = start
            .checked_add(len as usize)
            .filter(|&e| e <= buf.len())
            .ok_or_else(|| format!("chunk record of {len} bytes at {pos} overruns the chunk"))?;
        let rec = mcap::parse_record(op, &buf[start..end])
            .map_err(|e| format!("record at chunk offset {pos}: {e}"))?;
        note_record(rec, st, sink)?;
        pos = end;
    }
    Ok(())
}

/// Where the record bytes come from: mapped windows of the file (see `super::mapped`), or,
/// when it cannot be mapped, buffered reads.
enum Bytes<'f> {
    Mapped(super::mapped::Windows<'f>),
    Read {
        file: std::io::BufReader<&'f std::fs::File>,
        body: Vec<u8>,
    },
}

/// A record header that could not be read whole.
enum Head {
    /// The file ends exactly here.
    End,
    /// Fewer than 9 bytes are left.
    Short,
}

impl<'f> Bytes<'f> {
    fn reading(file: &'f std::fs::File) -> Bytes<'f> {
        Bytes::Read {
            file: std::io::BufReader::with_capacity(1 << 20, file),
            body: Vec::new(),
        }
    }

    /// The opcode and length of the record at `pos` (records are asked for in file order).
    fn head(&mut self, pos: u64, total: u64) -> Result<(u8, u64), Head> {
        let mut head = [0u8; 9];
        match self {
            Bytes::Mapped(w) => match total.saturating_sub(pos) {
                0 => return Err(Head::End),
                1..=8 => return Err(Head::Short),
                _ => head.copy_from_slice(w.range(pos, 9).ok_or(Head::Short)?),
            },
            Bytes::Read { file, .. } => match read_full(file, &mut head) {
                Ok(9) => {}
                Ok(0) => return Err(Head::End),
                Ok(_) | Err(_) => return Err(Head::Short),
            },
        }
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or([0; 8]));
        Ok((head[0], len))
    }

    /// The `len` bytes of the body of the record at `pos`; `None` when they cannot be read.
    fn body(&mut self, pos: u64, len: u64) -> Option<&[u8]> {
        match self {
            Bytes::Mapped(w) => w.range(pos + 9, len),
            Bytes::Read { file, body } => {
                // Into reserved capacity: zero-filling the body first cost as much as a copy.
                body.clear();
                body.reserve_exact(usize::try_from(len).ok()?);
                match file.take(len).read_to_end(body) {
                    Ok(n) if n as u64 == len => Some(body),
                    _ => None,
                }
            }
        }
    }
}

impl LogReader for McapReader {
    fn format(&self) -> Format {
        Format::Mcap
    }

    fn read(&self, path: &Path, total: u64, sink: &mut dyn Sink) -> ReadEnd {
        let file = match std::fs::File::open(path) {
            Ok(f) => f,
            Err(e) => return ReadEnd::fatal(0, &format!("cannot open: {e}")),
        };
        // Only bytes the file holds now are mapped: a log cut since `total` was measured then
        // reads as cut short instead of faulting.
        let now = file.metadata().map_or(total, |m| m.len().min(total));
        let bytes = match super::mapped::Windows::new(&file, now) {
            Some(w) => Bytes::Mapped(w),
            None => Bytes::reading(&file),
        };
        read_records(bytes, total, sink)
    }
}

/// The linear scan of a log of `total` bytes.
fn read_records(mut bytes: Bytes<'_>, total: u64, sink: &mut dyn Sink) -> ReadEnd {
    let magic_ok = match &mut bytes {
        Bytes::Mapped(w) => w.range(0, 8) == Some(&mcap::MAGIC[..]),
        Bytes::Read { file, .. } => {
            let mut magic = [0u8; 8];
            file.read_exact(&mut magic).is_ok() && &magic == mcap::MAGIC
        }
    };
    if !magic_ok {
        return ReadEnd::fatal(0, "not an MCAP file (bad magic)");
    }
    let mut st = State {
        schemas: HashMap::new(),
        channels: HashMap::new(),
        next_channel: 0,
    };
    let mut pos: u64 = 8;
    let mut end = ReadEnd::default();
    let mut chunk = Vec::new();
    let mut zstd_ctx = None;
    loop {
        let (op, len) = match bytes.head(pos, total) {
            Ok(h) => h,
            Err(Head::End) => {
                return end.cut(
                    pos,
                    total,
                    "file ends without a footer (truncated recording)",
                );
            }
            Err(Head::Short) => {
                return end.cut(pos, total, "record header cut short (truncated recording)");
            }
        };
        if op == mcap::records::op::FOOTER {
            return end.finish(total);
        }
        if len > total.saturating_sub(pos + 9) || len > MAX_RECORD {
            return end.cut(
                pos,
                total,
                &format!("record of {len} bytes at offset {pos} runs past the end of the file"),
            );
        }
        let Some(body) = bytes.body(pos, len) else {
            return end.cut(pos, total, "record body cut short (truncated recording)");
        };
        let rec = match mcap::parse_record(op, body) {
            Ok(r) => r,
            Err(e) => {
                end.skip(
                    9 + len,
                    format!("corrupt record (opcode {op:#04x}) at offset {pos}: {e}"),
                );
                pos += 9 + len;
                continue;
            }
        };
        let res = match rec {
            Record::Chunk { header, data } => decompress(
                &mut zstd_ctx,
                &header.compression,
                &data,
                header.uncompressed_size,
                &mut chunk,
            )
            .and_then(|()| walk_chunk(&chunk, &mut st, sink))
            .map_err(|e| format!("chunk at offset {pos}: {e}")),
            // Summary and index records repeat what the data section said.
            Record::DataEnd(_) => return end.finish(total),
            other => note_record(other, &mut st, sink).map_err(|e| format!("at offset {pos}: {e}")),
        };
        // A corrupt chunk loses its own messages only: the framing around it is intact.
        if let Err(e) = res {
            end.skip(9 + len, e);
        }
        pos += 9 + len;
    }
}

fn read_full(r: &mut dyn Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// Everything a reader reports, in order.
    #[derive(Default, PartialEq, Debug)]
    struct Seen(Vec<String>);

    impl Sink for Seen {
        fn channel(&mut self, id: u32, c: SourceChannel) {
            self.0.push(format!("channel {id} {} {}", c.topic, c.ty));
        }
        fn message(&mut self, id: u32, seq: u32, log: i64, publish: i64, data: &[u8]) {
            let h = blake3::hash(data);
            self.0
                .push(format!("message {id} {seq} {log} {publish} {h}"));
        }
    }

    fn log(compression: Option<mcap::Compression>) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(3000))
            .create(&mut out)
            .unwrap();
        let s = w
            .add_schema("pkg/msg/Blob", "ros2msg", b"uint8[] data")
            .unwrap();
        let ch = w.add_channel(s, "/blob", "cdr", &BTreeMap::new()).unwrap();
        for i in 0..200u32 {
            let data: Vec<u8> = (0..(i * 13 % 700)).map(|k| (k * i % 256) as u8).collect();
            let h = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: i,
                log_time: 1000 + u64::from(i),
                publish_time: 999 + u64::from(i),
            };
            w.write_to_known_channel(&h, &data).unwrap();
        }
        w.finish().unwrap();
        drop(w);
        out.into_inner()
    }

    fn scan(file: &std::fs::File, total: u64, mapped: bool) -> (Seen, ReadEnd) {
        let bytes = match mapped {
            true => Bytes::Mapped(super::super::mapped::Windows::new(file, total).unwrap()),
            false => Bytes::reading(file),
        };
        let mut seen = Seen::default();
        let end = read_records(bytes, total, &mut seen);
        (seen, end)
    }

    /// The buffered reads are the fallback for files that cannot be mapped: both must see the
    /// same records and the same damage, whole or cut anywhere.
    #[test]
    fn mapped_and_buffered_reads_see_the_same_log() {
        let path = std::env::temp_dir().join(format!("sogm-mcap-src-{}.mcap", std::process::id()));
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let bytes = log(compression);
            for cut in [
                bytes.len(),
                bytes.len() - 1,
                bytes.len() / 2,
                4000,
                17,
                8,
                3,
                0,
            ] {
                std::fs::write(&path, &bytes[..cut]).unwrap();
                let file = std::fs::File::open(&path).unwrap();
                let (a, end_a) = scan(&file, cut as u64, true);
                let (b, end_b) = scan(&file, cut as u64, false);
                assert_eq!(a, b, "{compression:?} cut at {cut}");
                assert_eq!(
                    (end_a.fatal, end_a.bytes_unread, &end_a.errors),
                    (end_b.fatal, end_b.bytes_unread, &end_b.errors),
                    "{compression:?} cut at {cut}"
                );
                if cut == bytes.len() {
                    assert_eq!(a.0.len(), 201, "one channel and 200 messages");
                    assert!(end_a.errors.is_empty(), "{:?}", end_a.errors);
                }
            }
        }
        std::fs::remove_file(&path).unwrap();
    }
}
