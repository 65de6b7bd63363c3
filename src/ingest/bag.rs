//! ROS 1 bag (format 2.0) reader: a linear scan of records, chunks decompressed one at a time
//! (none, bz2, lz4), connections taken from wherever they appear, several per topic allowed.

use super::{Format, LogReader, ReadEnd, Sink, SourceChannel};
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
/// Largest record or decompressed chunk accepted.
const MAX_RECORD: u64 = 1 << 30;

pub struct BagReader;

fn fields(header: &[u8]) -> Result<HashMap<&str, &[u8]>, String> {
    let mut out = HashMap::new();
    let mut p = 0usize;
    while p < header.len() {
        if header.len() - p < 4 {
            return Err("header field length cut".into());
        }
        let n =
            u32::from_le_bytes([header[p], header[p + 1], header[p + 2], header[p + 3]]) as usize;
        p += 4;
        let f = header
            .get(p..p + n)
            .ok_or("header field overruns its header")?;
        p += n;
        let eq = f
            .iter()
            .position(|b| *b == b'=')
            .ok_or("header field without '='")?;
        let name = std::str::from_utf8(&f[..eq]).map_err(|_| "header field name is not UTF-8")?;
        out.insert(name, &f[eq + 1..]);
    }
    Ok(out)
}

fn u32_of(f: &HashMap<&str, &[u8]>, k: &str) -> Result<u32, String> {
    let v = f.get(k).ok_or_else(|| format!("record without {k}"))?;
    Ok(u32::from_le_bytes(
        v.get(..4)
            .ok_or(format!("{k} too short"))?
            .try_into()
            .map_err(|_| "len")?,
    ))
}

struct State {
    conns: HashMap<u32, u32>,
    seq: HashMap<u32, u32>,
    next: u32,
}

/// Handles one record (outside or inside a chunk); returns the chunk payload to walk, if any.
fn record(
    header: &[u8],
    data: &[u8],
    st: &mut State,
    sink: &mut dyn Sink,
) -> Result<Option<Vec<u8>>, String> {
    let f = fields(header)?;
    let op = *f
        .get("op")
        .and_then(|v| v.first())
        .ok_or("record without op")?;
    match op {
        0x07 => {
            let conn = u32_of(&f, "conn")?;
            if st.conns.contains_key(&conn) {
                return Ok(None);
            }
            let topic =
                String::from_utf8_lossy(f.get("topic").copied().unwrap_or_default()).to_string();
            let cf = fields(data)?;
            let ty =
                String::from_utf8_lossy(cf.get("type").copied().unwrap_or_default()).to_string();
            let def = cf
                .get("message_definition")
                .copied()
                .unwrap_or_default()
                .to_vec();
            let id = st.next;
            st.next += 1;
            st.conns.insert(conn, id);
            sink.channel(
                id,
                SourceChannel {
                    topic,
                    ty,
                    message_encoding: "ros1".into(),
                    schema_encoding: "ros1msg".into(),
                    schema: def,
                    source_id: conn,
                },
            );
        }
        0x02 => {
            let conn = u32_of(&f, "conn")?;
            let t = f
                .get("time")
                .filter(|v| v.len() >= 8)
                .ok_or("message without time")?;
            let sec = u32::from_le_bytes([t[0], t[1], t[2], t[3]]) as i64;
            let nsec = u32::from_le_bytes([t[4], t[5], t[6], t[7]]) as i64;
            let ns = sec * 1_000_000_000 + nsec;
            let id = *st
                .conns
                .get(&conn)
                .ok_or_else(|| format!("message on unknown connection {conn}"))?;
            let s = st.seq.entry(id).or_insert(0);
            *s += 1;
            sink.message(id, *s, ns, ns, data);
        }
        0x05 => {
            let comp = String::from_utf8_lossy(f.get("compression").copied().unwrap_or(b"none"))
                .to_string();
            let size = u32_of(&f, "size")? as u64;
            if size > MAX_RECORD {
                return Err(format!("chunk claims {size} bytes"));
            }
            let mut out = Vec::with_capacity(size as usize);
            match comp.as_str() {
                "none" => out.extend_from_slice(data),
                "bz2" => {
                    bzip2::read::BzDecoder::new(data)
                        .take(size + 1)
                        .read_to_end(&mut out)
                        .map_err(|e| format!("bz2: {e}"))?;
                }
                "lz4" => {
                    lz4_flex::frame::FrameDecoder::new(data)
                        .take(size + 1)
                        .read_to_end(&mut out)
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
            return Ok(Some(out));
        }
        _ => {}
    }
    Ok(None)
}

fn split(buf: &[u8], pos: usize) -> Result<(&[u8], &[u8], usize), String> {
    let rd = |p: usize| -> Result<usize, String> {
        Ok(u32::from_le_bytes(
            buf.get(p..p + 4)
                .ok_or("length cut")?
                .try_into()
                .map_err(|_| "len")?,
        ) as usize)
    };
    let hl = rd(pos)?;
    let h = buf.get(pos + 4..pos + 4 + hl).ok_or("header overruns")?;
    let dl = rd(pos + 4 + hl)?;
    let d = buf
        .get(pos + 8 + hl..pos + 8 + hl + dl)
        .ok_or("data overruns")?;
    Ok((h, d, pos + 8 + hl + dl))
}

impl LogReader for BagReader {
    fn format(&self) -> Format {
        Format::Bag
    }

    fn read(&self, path: &Path, total: u64, sink: &mut dyn Sink) -> ReadEnd {
        let mut file = match std::fs::File::open(path) {
            Ok(f) => std::io::BufReader::with_capacity(1 << 20, f),
            Err(e) => return ReadEnd::fatal(0, &format!("cannot open: {e}")),
        };
        let mut magic = [0u8; 13];
        if file.read_exact(&mut magic).is_err() || magic != MAGIC {
            return ReadEnd::fatal(0, "not a ROS 1 bag (format 2.0 magic missing)");
        }
        let mut st = State {
            conns: HashMap::new(),
            seq: HashMap::new(),
            next: 0,
        };
        let mut end = ReadEnd::default();
        let mut pos: u64 = 13;
        let (mut header, mut data) = (Vec::new(), Vec::new());
        loop {
            let mut len = [0u8; 4];
            match file.read(&mut len[..1]) {
                Ok(0) => return end,
                Ok(_) => {}
                Err(e) => return end.cut(pos, total, &e.to_string()),
            }
            if file.read_exact(&mut len[1..]).is_err() {
                return end.cut(pos, total, "record length cut short (truncated recording)");
            }
            let hl = u32::from_le_bytes(len) as u64;
            if hl > total.saturating_sub(pos + 4) || hl > MAX_RECORD {
                return end.cut(
                    pos,
                    total,
                    &format!(
                        "record header of {hl} bytes at offset {pos} runs past the end of the file"
                    ),
                );
            }
            header.resize(hl as usize, 0);
            if file.read_exact(&mut header).is_err() || file.read_exact(&mut len).is_err() {
                return end.cut(pos, total, "record cut short (truncated recording)");
            }
            let dl = u32::from_le_bytes(len) as u64;
            if dl > total.saturating_sub(pos + 8 + hl) || dl > MAX_RECORD {
                return end.cut(
                    pos,
                    total,
                    &format!(
                        "record data of {dl} bytes at offset {pos} runs past the end of the file"
                    ),
                );
            }
            data.resize(dl as usize, 0);
            if file.read_exact(&mut data).is_err() {
                return end.cut(pos, total, "record data cut short (truncated recording)");
            }
            let rec_len = 8 + hl + dl;
            match record(&header, &data, &mut st, sink) {
                Ok(Some(chunk)) => {
                    let mut p = 0usize;
                    while p < chunk.len() {
                        match split(&chunk, p)
                            .and_then(|(h, d, next)| record(h, d, &mut st, sink).map(|_| next))
                        {
                            Ok(next) => p = next,
                            Err(e) => {
                                end.skip(
                                    0,
                                    format!("chunk at offset {pos}, inner offset {p}: {e}"),
                                );
                                break;
                            }
                        }
                    }
                }
                Ok(None) => {}
                Err(e) => end.skip(rec_len, format!("record at offset {pos}: {e}")),
            }
            pos += rec_len;
        }
    }
}
