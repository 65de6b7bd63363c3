//! MCAP reader: a linear scan of the records (chunked or not, zstd / lz4 / none, summary or not),
//! framed here so that every error names its byte offset and a truncated file still yields all
//! complete records before the damage. Record parsing is the `mcap` crate's.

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

impl LogReader for McapReader {
    fn format(&self) -> Format {
        Format::Mcap
    }

    fn read(&self, path: &Path, total: u64, sink: &mut dyn Sink) -> ReadEnd {
        let mut file = match std::fs::File::open(path) {
            Ok(f) => std::io::BufReader::with_capacity(1 << 20, f),
            Err(e) => return ReadEnd::fatal(0, &format!("cannot open: {e}")),
        };
        let file: &mut dyn Read = &mut file;
        let mut st = State {
            schemas: HashMap::new(),
            channels: HashMap::new(),
            next_channel: 0,
        };
        let mut magic = [0u8; 8];
        if file.read_exact(&mut magic).is_err() || &magic != mcap::MAGIC {
            return ReadEnd::fatal(0, "not an MCAP file (bad magic)");
        }
        let mut pos: u64 = 8;
        let mut end = ReadEnd::default();
        let mut body = Vec::new();
        let mut chunk = Vec::new();
        let mut zstd_ctx = None;
        loop {
            let mut head = [0u8; 9];
            match read_full(file, &mut head) {
                Ok(0) => {
                    return end.cut(
                        pos,
                        total,
                        "file ends without a footer (truncated recording)",
                    );
                }
                Ok(9) => {}
                Ok(_) | Err(_) => {
                    return end.cut(pos, total, "record header cut short (truncated recording)");
                }
            }
            let op = head[0];
            let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or([0; 8]));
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
            // Read into reserved capacity: zero-filling the body first cost as much as a copy.
            body.clear();
            body.reserve_exact(len as usize);
            match (&mut *file).take(len).read_to_end(&mut body) {
                Ok(n) if n as u64 == len => {}
                _ => return end.cut(pos, total, "record body cut short (truncated recording)"),
            }
            let rec = match mcap::parse_record(op, &body) {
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
                other => {
                    note_record(other, &mut st, sink).map_err(|e| format!("at offset {pos}: {e}"))
                }
            };
            // A corrupt chunk loses its own messages only: the framing around it is intact.
            if let Err(e) = res {
                end.skip(9 + len, e);
            }
            pos += 9 + len;
        }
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
