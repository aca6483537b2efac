//! The bus log (`bus.log` in a run directory): every message the recorder received in the
//! episodes it records, each with its receive time, in the order received.
//!
//! Format: the 8 bytes `HXBUSLOG`, a little-endian `u32` format version, then records, each a
//! little-endian `u32` length and that many bytes of [`Record`] in postcard's serde encoding
//! (varint integers, little-endian floats; see the postcard wire specification). A writer that
//! dies leaves a prefix of a record at the end at worst: [`read`] reports it as a truncated
//! tail and returns every record before it.

use crate::messages::{
    BodyState, LegCommand, NeighbourMessage, PolicyWeights, Stamp, StepInfo, Transition,
};
use crate::topics::Topic;
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

pub const MAGIC: &[u8; 8] = b"HXBUSLOG";
pub const VERSION: u32 = 4;
/// The largest record a reader accepts: a length beyond it is corruption, not a record.
const MAX_RECORD: u32 = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a bus log (it does not start with HXBUSLOG)")]
    NotALog { path: PathBuf },
    #[error("{path}: bus log format {found}, this build reads {VERSION}")]
    Version { path: PathBuf, found: u32 },
    #[error("{path}: episode {wanted} is not in the log (it holds {available:?})")]
    NoEpisode {
        path: PathBuf,
        wanted: u64,
        available: Vec<u64>,
    },
    #[error("{path}: record {index} at byte {offset} does not decode: {message}")]
    Corrupt {
        path: PathBuf,
        index: usize,
        offset: u64,
        message: String,
    },
}

/// A group leader's actor weights as logged: only the `len` values in use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    pub stamp: Stamp,
    pub valid_from: u64,
    pub group: u8,
    pub values: Vec<f32>,
}

impl Weights {
    pub fn of(w: &PolicyWeights) -> Weights {
        let len = (w.len as usize).min(w.values.len());
        Weights {
            stamp: w.stamp,
            valid_from: w.valid_from,
            group: w.group,
            values: w.values[..len].to_vec(),
        }
    }
}

/// One message of the bus.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Message {
    State(BodyState),
    Info(StepInfo),
    Command(LegCommand),
    Neighbour(NeighbourMessage),
    Transition(Transition),
    Weights(Weights),
}

/// The kinds of [`Message`], for counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    State,
    Info,
    Command,
    Neighbour,
    Transition,
    Weights,
}

impl Kind {
    pub const ALL: [Kind; 6] = [
        Kind::State,
        Kind::Info,
        Kind::Command,
        Kind::Neighbour,
        Kind::Transition,
        Kind::Weights,
    ];

    /// The bus topic the kind travels on.
    pub fn topic(self) -> Topic {
        match self {
            Kind::State => Topic::BodyState,
            Kind::Info => Topic::StepInfo,
            Kind::Command => Topic::LegCommand,
            Kind::Neighbour => Topic::Neighbour,
            Kind::Transition => Topic::Transition,
            Kind::Weights => Topic::Weights,
        }
    }
}

impl Message {
    pub fn kind(&self) -> Kind {
        match self {
            Message::State(_) => Kind::State,
            Message::Info(_) => Kind::Info,
            Message::Command(_) => Kind::Command,
            Message::Neighbour(_) => Kind::Neighbour,
            Message::Transition(_) => Kind::Transition,
            Message::Weights(_) => Kind::Weights,
        }
    }

    /// The episode the message belongs to (weights carry none).
    pub fn episode(&self) -> Option<u64> {
        match self {
            Message::State(m) => Some(m.episode),
            Message::Info(m) => Some(m.episode),
            Message::Command(m) => Some(m.episode),
            Message::Neighbour(m) => Some(m.episode),
            Message::Transition(m) => Some(m.episode),
            Message::Weights(_) => None,
        }
    }

    pub fn stamp(&self) -> Stamp {
        match self {
            Message::State(m) => m.stamp,
            Message::Info(m) => m.stamp,
            Message::Command(m) => m.stamp,
            Message::Neighbour(m) => m.stamp,
            Message::Transition(m) => m.stamp,
            Message::Weights(m) => m.stamp,
        }
    }
}

/// A message and when the recorder took it off the bus.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Written as its nanoseconds (a varint).
    pub received: crate::clock::Monotonic,
    pub message: Message,
}

/// Appends records to a bus log. Writing reuses one buffer: no allocation per record.
pub struct LogWriter {
    path: PathBuf,
    out: BufWriter<File>,
    scratch: Vec<u8>,
    bytes: u64,
}

impl LogWriter {
    /// Creates (or truncates) the log at `path` and writes its header.
    pub fn create(path: &Path) -> Result<LogWriter, LogError> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(io)?;
        let mut out = BufWriter::with_capacity(1 << 16, file);
        out.write_all(MAGIC).map_err(io)?;
        out.write_all(&VERSION.to_le_bytes()).map_err(io)?;
        Ok(LogWriter {
            path: path.to_path_buf(),
            out,
            scratch: Vec::with_capacity(4096),
            bytes: (MAGIC.len() + 4) as u64,
        })
    }

    fn io(&self, source: std::io::Error) -> LogError {
        LogError::Io {
            path: self.path.clone(),
            source,
        }
    }

    /// Appends `record`; returns the bytes it took, its length prefix included.
    pub fn write(&mut self, record: &Record) -> Result<u64, LogError> {
        let mut buf = std::mem::take(&mut self.scratch);
        buf.clear();
        let buf = postcard::to_extend(record, buf).map_err(|e| {
            self.io(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                e.to_string(),
            ))
        })?;
        let len = buf.len() as u32;
        let written = self
            .out
            .write_all(&len.to_le_bytes())
            .and_then(|()| self.out.write_all(&buf));
        self.bytes += 4 + u64::from(len);
        self.scratch = buf;
        written.map_err(|e| self.io(e))?;
        Ok(4 + u64::from(len))
    }

    /// Bytes written so far, header included.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Pushes what is buffered to the file (the recorder does it after each episode).
    pub fn flush(&mut self) -> Result<(), LogError> {
        self.out.flush().map_err(|e| self.io(e))
    }
}

/// A log read back: its records, and a truncated tail if the writer died mid-record.
#[derive(Debug)]
pub struct BusLog {
    pub records: Vec<Record>,
    /// Byte offset and length of an incomplete last record.
    pub truncated: Option<(u64, u64)>,
}

impl BusLog {
    /// How many records of each kind.
    pub fn count(&self, kind: Kind) -> usize {
        self.records
            .iter()
            .filter(|r| r.message.kind() == kind)
            .count()
    }

    /// The episodes that have a body state in the log, in order.
    pub fn episodes(&self) -> Vec<u64> {
        let mut e: Vec<u64> = self
            .records
            .iter()
            .filter_map(|r| match &r.message {
                Message::State(s) => Some(s.episode),
                _ => None,
            })
            .collect();
        e.sort_unstable();
        e.dedup();
        e
    }
}

/// One episode of a log: its body states in step order, and its step infos by step.
#[derive(Debug)]
pub struct EpisodeLog {
    pub number: u64,
    pub states: Vec<BodyState>,
    pub infos: std::collections::BTreeMap<u64, StepInfo>,
}

/// Episode `wanted` of the log at `path` (default: the last one it holds).
pub fn read_episode(path: &Path, wanted: Option<u64>) -> Result<EpisodeLog, LogError> {
    let log = read(path)?;
    let available = log.episodes();
    let number = match (wanted, available.last()) {
        (Some(w), _) if available.contains(&w) => w,
        (None, Some(&last)) => last,
        (w, _) => {
            return Err(LogError::NoEpisode {
                path: path.to_path_buf(),
                wanted: w.unwrap_or(0),
                available,
            });
        }
    };
    let mut states = Vec::new();
    let mut infos = std::collections::BTreeMap::new();
    for r in log.records {
        match r.message {
            Message::State(s) if s.episode == number => states.push(s),
            Message::Info(i) if i.episode == number => {
                infos.insert(i.stamp.step, i);
            }
            _ => {}
        }
    }
    states.sort_by_key(|s| s.stamp.step);
    Ok(EpisodeLog {
        number,
        states,
        infos,
    })
}

/// Reads the whole log at `path`.
pub fn read(path: &Path) -> Result<BusLog, LogError> {
    let io = |source| LogError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    let mut input = BufReader::with_capacity(1 << 16, file);
    let mut header = [0u8; 12];
    if input.read_exact(&mut header).is_err() || &header[..8] != MAGIC {
        return Err(LogError::NotALog {
            path: path.to_path_buf(),
        });
    }
    let found = u32::from_le_bytes(header[8..].try_into().expect("4 bytes"));
    if found != VERSION {
        return Err(LogError::Version {
            path: path.to_path_buf(),
            found,
        });
    }
    let mut offset = header.len() as u64;
    let mut records = Vec::new();
    let mut buf = Vec::new();
    while offset < size {
        let remaining = size - offset;
        let mut len = [0u8; 4];
        let len = if remaining >= 4 {
            input.read_exact(&mut len).map_err(io)?;
            u32::from_le_bytes(len)
        } else {
            0
        };
        if remaining < 4 || u64::from(len) > remaining - 4 {
            return Ok(BusLog {
                records,
                truncated: Some((offset, remaining)),
            });
        }
        let corrupt = |message: String| LogError::Corrupt {
            path: path.to_path_buf(),
            index: records.len(),
            offset,
            message,
        };
        if len > MAX_RECORD {
            return Err(corrupt(format!("length {len} exceeds {MAX_RECORD}")));
        }
        buf.resize(len as usize, 0);
        input.read_exact(&mut buf).map_err(io)?;
        let record: Record = postcard::from_bytes(&buf).map_err(|e| corrupt(e.to_string()))?;
        records.push(record);
        offset += 4 + u64::from(len);
    }
    Ok(BusLog {
        records,
        truncated: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn records() -> Vec<Record> {
        let mut state = BodyState {
            episode: 2,
            seq: 7,
            ..BodyState::default()
        };
        state.joint_angle[4] = -0.25;
        state.stamp.step = 3;
        let mut weights = PolicyWeights {
            stamp: Stamp::default(),
            valid_from: 40,
            group: 1,
            len: 3,
            values: [0.0; crate::messages::MAX_PARAMS],
        };
        weights.values[..3].copy_from_slice(&[1.0, -2.0, 0.5]);
        let command = LegCommand {
            leg: 4,
            command: [0.1, f32::MIN_POSITIVE, -1.5],
            ..LegCommand::default()
        };
        [
            Message::State(state),
            Message::Info(StepInfo::default()),
            Message::Command(command),
            Message::Neighbour(NeighbourMessage::default()),
            Message::Transition(Transition::default()),
            Message::Weights(Weights::of(&weights)),
        ]
        .into_iter()
        .enumerate()
        .map(|(i, message)| Record {
            received: crate::clock::Monotonic::from_ns(1_000 + i as u64),
            message,
        })
        .collect()
    }

    fn write(path: &Path, records: &[Record]) {
        let mut w = LogWriter::create(path).unwrap();
        for r in records {
            w.write(r).unwrap();
        }
        w.flush().unwrap();
        assert_eq!(w.bytes(), std::fs::metadata(path).unwrap().len());
    }

    #[test]
    fn records_round_trip_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bus.log");
        let written = records();
        write(&path, &written);
        let log = read(&path).unwrap();
        assert_eq!(log.records, written);
        assert_eq!(log.truncated, None);
        for kind in Kind::ALL {
            assert_eq!(log.count(kind), 1, "{kind:?}");
        }
        assert_eq!(log.episodes(), [2]);
        let Message::Weights(w) = &log.records[5].message else {
            panic!("weights")
        };
        assert_eq!(w.values, [1.0, -2.0, 0.5]);
    }

    #[test]
    fn a_truncated_tail_is_reported_and_the_rest_reads() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bus.log");
        let written = records();
        write(&path, &written);
        let full = std::fs::metadata(&path).unwrap().len();
        for cut in [1, 3, 5, 20] {
            let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
            file.set_len(full - cut).unwrap();
            let log = read(&path).unwrap();
            assert_eq!(log.records, written[..5], "cut {cut}");
            let (offset, len) = log.truncated.expect("truncated");
            assert_eq!(offset + len, full - cut);
            write(&path, &written);
        }
    }

    #[test]
    fn other_files_and_corrupt_records_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bus.log");
        std::fs::write(&path, b"steps,reward\n1,2\n").unwrap();
        assert!(matches!(read(&path), Err(LogError::NotALog { .. })));
        write(&path, &records());
        let mut bytes = std::fs::read(&path).unwrap();
        // The first record: header (12 bytes), length (4), receive time 1000 as a varint (2),
        // then the message's enum tag, made one that names no kind.
        assert_eq!(bytes[18], 0, "the tag of a body state");
        bytes[18] = 0x7f;
        std::fs::write(&path, &bytes).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("record 0 at byte 12"), "{e}");
    }
}
