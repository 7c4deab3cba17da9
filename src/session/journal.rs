//! The session journal: every frame the host sends and every reply, the nodes' streamed
//! telemetry and poses thinned to [`STREAM_EVERY`] (and every change of mode or faults),
//! the operator's actions and each captured sample, appended as JSON Lines
//! (`wirecal-session(5)`).
//!
//! One record per line: `{"t": <s since the session started>, "kind": ..., ...}`. Frames are
//! buffered; a captured sample is flushed and `fsync`ed at once, so a crash or a power cut
//! loses no captured sample (at worst the frames since the last sample, and a truncated last
//! line, which [`read_journal`] tolerates).

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::link::LinkHandle;
pub use crate::link::host::Direction;
use crate::link::host::{RecordError, Recorder};
use crate::model::{ExternalPose, Pose, Sample};

/// An external pose as journaled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExternalRecord {
    /// x, y, z (m), rotation vector (rad).
    pub pose: [f64; 6],
    #[serde(default)]
    pub sigma_position: Option<f64>,
    #[serde(default)]
    pub sigma_orientation: Option<f64>,
    /// The rotation matrix, row by row, exactly: the rotation vector in `pose` comes back
    /// only to within rounding, and a replay must solve the same problem bit for bit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation: Option<[f64; 9]>,
}

impl ExternalRecord {
    /// The pose: the exact rotation matrix when it is journaled (and a rotation), else the
    /// rotation vector.
    pub fn to_pose(&self) -> Pose {
        let from_vector = Pose::from_array(self.pose);
        match self.rotation {
            Some(m) if m.iter().all(|x| x.is_finite()) => {
                let r = nalgebra::Matrix3::from_row_slice(&m);
                let orthonormal = (r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-9
                    && (r.determinant() - 1.0).abs() < 1e-9;
                if orthonormal {
                    Pose {
                        position: from_vector.position,
                        rotation: nalgebra::Rotation3::from_matrix_unchecked(r),
                    }
                } else {
                    from_vector
                }
            }
            _ => from_vector,
        }
    }

    pub fn from_external(e: &ExternalPose) -> ExternalRecord {
        let m = e.pose.rotation.matrix();
        ExternalRecord {
            pose: e.pose.to_array(),
            sigma_position: e.sigma_position,
            sigma_orientation: e.sigma_orientation,
            rotation: Some([
                m[(0, 0)],
                m[(0, 1)],
                m[(0, 2)],
                m[(1, 0)],
                m[(1, 1)],
                m[(1, 2)],
                m[(2, 0)],
                m[(2, 1)],
                m[(2, 2)],
            ]),
        }
    }
}

/// What one journal line holds, besides its time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Entry {
    /// A session starts (every `Journal::open` writes one): wall-clock start, version.
    Session { unix_time: f64, wirecal: String },
    /// A frame sent to the nodes, as its line text without the newline.
    Tx { port: usize, line: String },
    /// A frame received, as its line text without the newline.
    Rx { port: usize, line: String },
    /// Something the operator did or the wizard decided, in words.
    Action { text: String },
    /// A captured sample.
    Sample {
        id: String,
        readings: Vec<f64>,
        #[serde(default)]
        tensions: Option<Vec<f64>>,
        #[serde(default)]
        external: Option<ExternalRecord>,
    },
}

impl Entry {
    /// The entry of a captured sample.
    pub fn sample(sample: &Sample) -> Entry {
        Entry::Sample {
            id: sample.id.clone(),
            readings: sample.readings.clone(),
            tensions: sample.tensions.clone(),
            external: sample.external.as_ref().map(ExternalRecord::from_external),
        }
    }
}

/// One journal line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Seconds since the session started (monotonic clock).
    pub t: f64,
    #[serde(flatten)]
    pub entry: Entry,
}

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Corrupt {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

fn io_at(path: &Path) -> impl Fn(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_owned(),
        source,
    }
}

/// A journal continued by [`Journal::resume`].
pub struct Resumed {
    pub journal: Journal,
    /// The complete records it held (`cut`: what was set aside).
    pub contents: JournalContents,
    /// Where the cut last line was kept, if there was one.
    pub set_aside: Option<PathBuf>,
}

/// How many names [`create_first_free`] tries.
const NAME_TRIES: usize = 10_000;

/// Create exclusively the first of `name(1)`, `name(2)`, … that does not exist (a link
/// there counts as existing and is not followed).
fn create_first_free(name: impl Fn(usize) -> PathBuf) -> Result<(PathBuf, File), JournalError> {
    for k in 1..=NAME_TRIES {
        let path = name(k);
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(file) => return Ok((path, file)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(io_at(&path)(e)),
        }
    }
    let last = name(NAME_TRIES);
    Err(io_at(&last)(std::io::Error::new(
        std::io::ErrorKind::AlreadyExists,
        format!("{NAME_TRIES} files of this name exist already"),
    )))
}

/// Keep `bytes` in a new file `<path>.cut-<n>` (the first free `n` from 1), on disk before
/// the journal is cut.
fn write_side_file(path: &Path, bytes: &[u8]) -> Result<PathBuf, JournalError> {
    let (side, mut f) = create_first_free(|n| {
        let mut name = path.as_os_str().to_owned();
        name.push(format!(".cut-{n}"));
        PathBuf::from(name)
    })?;
    f.write_all(bytes).map_err(io_at(&side))?;
    f.sync_all().map_err(io_at(&side))?;
    Ok(side)
}

/// An open journal, appending.
pub struct Journal {
    path: PathBuf,
    file: BufWriter<File>,
    start: Instant,
    frames: bool,
    streamed: StreamThinner,
}

/// Thins the nodes' streamed frames (see [`STREAM_EVERY`]).
#[derive(Debug, Default)]
pub struct StreamThinner {
    /// Per (port, node, kind): when the last was kept and the state it carried.
    kept: HashMap<(usize, String, String), (f64, String)>,
}

impl StreamThinner {
    /// Whether received frame `line` of `port`, at `now` s, is kept: any but a streamed
    /// one, and a streamed one once per [`STREAM_EVERY`] per node, or when its mode or
    /// faults changed.
    pub fn keep(&mut self, port: usize, line: &str, now: f64) -> bool {
        let Some((node, kind, state)) = streamed_frame(line) else {
            return true;
        };
        let key = (port, node, kind);
        let keep = match self.kept.get(&key) {
            Some((at, last)) => now - at >= STREAM_EVERY || *last != state,
            None => true,
        };
        if keep {
            self.kept.insert(key, (now, state));
        }
        keep
    }
}

/// A node streams telemetry (TLM) and poses (POSE) at tens of hertz, nearly all of a
/// journal's size: one of each per node is kept per this many seconds, and every one whose
/// mode or faults differ from the last kept. Host frames, replies and everything else are
/// kept whole.
pub const STREAM_EVERY: f64 = 0.2;

/// The node, the kind and the state (mode and faults) of a streamed frame's line
/// (`$dst,src,seq,TLM,time,length,speed,tension,mode,faults*crc`); `None` for any other.
fn streamed_frame(line: &str) -> Option<(String, String, String)> {
    let body = line.strip_prefix('$')?;
    let body = body.split_once('*').map_or(body, |(b, _)| b);
    let fields: Vec<&str> = body.split(',').collect();
    let kind = *fields.get(3)?;
    let node = fields.get(1)?.to_string();
    match kind {
        "TLM" => Some((node, kind.into(), fields.get(8..)?.join(","))),
        "POSE" => Some((node, kind.into(), String::new())),
        _ => None,
    }
}

impl Journal {
    /// Open (or create) the journal at `path` for appending, and write a `session` record.
    pub fn open(path: &Path) -> Result<Journal, JournalError> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io_at(path))?;
        Journal::start(path, file)
    }

    /// Create a new journal at `path`, which must not exist (nothing is appended to, or
    /// written through, what is there: a link is not followed).
    pub fn create(path: &Path) -> Result<Journal, JournalError> {
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(io_at(path))?;
        Journal::start(path, file)
    }

    /// Create a new journal in `dir` named `<stem>.jsonl`, or `<stem>-2.jsonl`, `-3`, …
    /// where that exists: each file is created exclusively, so two sessions started in the
    /// same second never share a journal.
    pub fn create_unique(dir: &Path, stem: &str) -> Result<Journal, JournalError> {
        let (path, file) = create_first_free(|k| match k {
            1 => dir.join(format!("{stem}.jsonl")),
            _ => dir.join(format!("{stem}-{k}.jsonl")),
        })?;
        Journal::start(&path, file)
    }

    /// Continue the journal at `path` (`--resume`): read it, set a partial last line (a
    /// crash in the middle of a write) aside into `<path>.cut-<n>` and cut it off, end the
    /// last complete record with its line feed if the crash took it, then append a
    /// `session` record. Every complete record stays as it was. The file must be a regular
    /// file (a link is not followed).
    pub fn resume(path: &Path) -> Result<Resumed, JournalError> {
        let io = io_at(path);
        let mut options = OpenOptions::new();
        options.read(true).append(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            options.custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK);
        }
        let mut file = options.open(path).map_err(&io)?;
        if !file.metadata().map_err(&io)?.is_file() {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a regular file",
            )));
        }
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut file, &mut bytes).map_err(&io)?;
        let contents = parse_journal(path, &bytes)?;
        let mut set_aside = None;
        let keep = match &contents.cut {
            Some(cut) => {
                let side = write_side_file(path, &cut.bytes)?;
                set_aside = Some(side);
                cut.offset
            }
            None => bytes.len() as u64,
        };
        if keep < bytes.len() as u64 {
            file.set_len(keep).map_err(&io)?;
        }
        if keep > 0 && bytes[keep as usize - 1] != b'\n' {
            file.write_all(b"\n").map_err(&io)?;
        }
        file.sync_all().map_err(&io)?;
        Ok(Resumed {
            journal: Journal::start(path, file)?,
            contents,
            set_aside,
        })
    }

    /// A journal on an open file: its first record is the `session` record.
    fn start(path: &Path, file: File) -> Result<Journal, JournalError> {
        let mut journal = Journal {
            path: path.to_owned(),
            file: BufWriter::new(file),
            start: Instant::now(),
            frames: true,
            streamed: StreamThinner::default(),
        };
        let unix_time = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        journal.append(Entry::Session {
            unix_time,
            wirecal: env!("CARGO_PKG_VERSION").into(),
        })?;
        journal.sync()?;
        Ok(journal)
    }

    /// Record frames (the default) or not: a session meant only for `wirecal replay` needs
    /// the actions and samples, and telemetry frames would be nearly all of its size.
    pub fn record_frames(mut self, on: bool) -> Journal {
        self.frames = on;
        self
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Seconds since the session started.
    pub fn elapsed(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Journal a frame line (its trailing newline, if any, is dropped). Buffered.
    pub fn record_frame(
        &mut self,
        direction: Direction,
        port: usize,
        line: &str,
    ) -> Result<(), JournalError> {
        if !self.frames {
            return Ok(());
        }
        let line = line.trim_end_matches(['\n', '\r']).to_owned();
        if direction == Direction::Rx && !self.streamed.keep(port, &line, self.elapsed()) {
            return Ok(());
        }
        self.append(match direction {
            Direction::Tx => Entry::Tx { port, line },
            Direction::Rx => Entry::Rx { port, line },
        })
    }

    /// Journal an operator action. Buffered.
    pub fn record_action(&mut self, text: &str) -> Result<(), JournalError> {
        self.append(Entry::Action { text: text.into() })
    }

    /// Journal a captured sample, then flush and `fsync`: when this returns `Ok`, the sample
    /// (and everything before it) is on disk.
    pub fn record_sample(&mut self, sample: &Sample) -> Result<(), JournalError> {
        self.append(Entry::sample(sample))?;
        self.sync()
    }

    /// Flush the buffer and `fsync` the file.
    pub fn sync(&mut self) -> Result<(), JournalError> {
        let path = &self.path;
        let io = |source| JournalError::Io {
            path: path.clone(),
            source,
        };
        self.file.flush().map_err(io)?;
        self.file.get_ref().sync_data().map_err(io)
    }

    fn append(&mut self, entry: Entry) -> Result<(), JournalError> {
        // An entry of strings and finite numbers always serialises; NaN readings become null
        // and are reported as corrupt on reading, which is the honest outcome.
        self.append_object(&serde_json::to_string(&entry).unwrap_or_default())
    }

    /// Append one line: the time, then the members of `object` (an entry as JSON). The same
    /// bytes as serialising a [`Record`]; written this way so that an entry serialised by the
    /// link's owner ([`Recorder::record_durable`]) is journaled exactly like one made here.
    fn append_object(&mut self, object: &str) -> Result<(), JournalError> {
        let Some(members) = object.trim().strip_prefix('{') else {
            return Err(JournalError::Io {
                path: self.path.clone(),
                source: std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    "a journal record must be a JSON object",
                ),
            });
        };
        let members = members.trim_start();
        let t = serde_json::to_string(&self.elapsed()).unwrap_or_default();
        let comma = if members.starts_with('}') { "" } else { "," };
        let line = format!("{{\"t\":{t}{comma}{members}\n");
        self.file
            .write_all(line.as_bytes())
            .map_err(|source| JournalError::Io {
                path: self.path.clone(),
                source,
            })
    }
}

/// The link records into the journal: frames and actions buffered, durable records (the
/// captured samples) flushed and `fsync`ed.
impl Recorder for Journal {
    fn record_frame(
        &mut self,
        direction: Direction,
        port: usize,
        line: &str,
    ) -> Result<(), RecordError> {
        Ok(Journal::record_frame(self, direction, port, line)?)
    }

    fn record_action(&mut self, text: &str) -> Result<(), RecordError> {
        Ok(Journal::record_action(self, text)?)
    }

    fn record_durable(&mut self, object: &str) -> Result<(), RecordError> {
        self.append_object(object)?;
        Ok(self.sync()?)
    }
}

/// Journaling a captured sample through the link that owns the journal.
pub trait RecordSample {
    /// Journal `sample` (flushed and `fsync`ed) in the link's journal, if it has one.
    fn record_sample(&self, sample: &Sample) -> Result<(), RecordError>;
}

impl RecordSample for LinkHandle {
    fn record_sample(&self, sample: &Sample) -> Result<(), RecordError> {
        self.record_durable(&serde_json::to_string(&Entry::sample(sample)).unwrap_or_default())
    }
}

impl Drop for Journal {
    fn drop(&mut self) {
        let _ = self.sync();
    }
}

/// The partial last line of a journal, cut short by a crash in the middle of a write (with
/// any NUL padding the file system left after it).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cut {
    /// Byte offset in the file where it starts.
    pub offset: u64,
    /// Its bytes, to the end of the file.
    pub bytes: Vec<u8>,
}

/// A journal as read back.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JournalContents {
    /// Each record with its 1-based line number.
    pub records: Vec<(usize, Record)>,
    /// The last line was cut short (a crash mid-write) and was left out: where and what.
    pub cut: Option<Cut>,
}

impl JournalContents {
    /// Whether a partial last line was left out.
    pub fn truncated_last_line(&self) -> bool {
        self.cut.is_some()
    }

    /// What a reader says about a partial last line it skipped (wirecal-session(5)
    /// promises that it says so), naming the file and the byte offset.
    pub fn cut_warning(&self, path: &Path) -> Option<String> {
        self.cut.as_ref().map(|c| {
            format!(
                "{}: the last line, from byte {} ({} bytes), is cut short (a crash in the \
                 middle of a write): skipped",
                path.display(),
                c.offset,
                c.bytes.len()
            )
        })
    }
}

/// Read a journal. A last line without its newline that does not parse (or NUL padding at
/// the end, which a crash can leave) is taken as cut short by a crash and skipped, with its
/// place in [`JournalContents::cut`]; any other line that does not parse is an error naming
/// it.
pub fn read_journal(path: &Path) -> Result<JournalContents, JournalError> {
    let bytes = crate::fsutil::read_regular(path, JOURNAL_LIMIT).map_err(io_at(path))?;
    parse_journal(path, &bytes)
}

/// The largest journal read, bytes: far beyond a day's session with every frame.
pub const JOURNAL_LIMIT: u64 = 4 << 30;

fn parse_journal(path: &Path, bytes: &[u8]) -> Result<JournalContents, JournalError> {
    let corrupt = |line: usize, message: String| JournalError::Corrupt {
        path: path.to_owned(),
        line,
        message,
    };
    // `None`: a record whose time is not a finite number.
    let parse =
        |line: &[u8]| serde_json::from_slice::<Record>(line).map(|r| r.t.is_finite().then_some(r));
    // NUL padding at the end is no part of any line.
    let data_end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    let body = &bytes[..data_end];
    let tail_start = body.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let mut records = Vec::new();
    let mut k = 0;
    for line in body[..tail_start].split(|&b| b == b'\n') {
        k += 1;
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        match parse(line) {
            Ok(Some(r)) => records.push((k, r)),
            Ok(None) => return Err(corrupt(k, "time `t` is not a finite number".into())),
            Err(e) => return Err(corrupt(k, e.to_string())),
        }
    }
    // `split` gives one empty piece after the last line feed; the tail is that line.
    let tail = &body[tail_start..];
    let padding = || {
        (data_end < bytes.len()).then(|| Cut {
            offset: data_end as u64,
            bytes: bytes[data_end..].to_vec(),
        })
    };
    let cut = if tail.iter().all(u8::is_ascii_whitespace) {
        padding()
    } else {
        match parse(tail) {
            // A last record whose line feed was lost is complete.
            Ok(Some(r)) => {
                records.push((k, r));
                padding()
            }
            Ok(None) => return Err(corrupt(k, "time `t` is not a finite number".into())),
            Err(_) => Some(Cut {
                offset: tail_start as u64,
                bytes: bytes[tail_start..].to_vec(),
            }),
        }
    };
    Ok(JournalContents { records, cut })
}

/// The captured samples of a journal, in order, for the calibration.
pub fn samples_from_journal(path: &Path) -> Result<Vec<Sample>, JournalError> {
    Ok(read_journal(path)?.samples())
}

impl JournalContents {
    /// Every captured sample, in journal order (a redo appears again under its id).
    pub fn samples(&self) -> Vec<Sample> {
        self.records
            .iter()
            .filter_map(|(_, r)| r.entry.to_sample())
            .collect()
    }
}

impl Entry {
    /// The captured sample this record holds, if it is one.
    pub fn to_sample(&self) -> Option<Sample> {
        match self {
            Entry::Sample {
                id,
                readings,
                tensions,
                external,
            } => Some(Sample {
                id: id.clone(),
                readings: readings.clone(),
                tensions: tensions.clone(),
                external: external.as_ref().map(|e| ExternalPose {
                    pose: e.to_pose(),
                    sigma_position: e.sigma_position,
                    sigma_orientation: e.sigma_orientation,
                }),
            }),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The journal writes the time and an entry's members itself; the bytes must be those of
    /// the serialised [`Record`], which the journal's format (and every replay) is defined by.
    #[test]
    fn a_line_is_the_serialised_record() {
        let entries = [
            Entry::Session {
                unix_time: 1.5e9,
                wirecal: "0.1.0".into(),
            },
            Entry::Tx {
                port: 1,
                line: "$1,0,7,HB*1A2B".into(),
            },
            Entry::Action {
                text: "attach \"w1\"".into(),
            },
            Entry::Sample {
                id: "p1".into(),
                readings: vec![1.25, f64::NAN, 1e-7],
                tensions: None,
                external: Some(ExternalRecord {
                    pose: [0.1, 0.2, 0.3, 0.0, -0.01, 1e20],
                    sigma_position: Some(5e-4),
                    sigma_orientation: None,
                    rotation: None,
                }),
            },
        ];
        let dir = std::env::temp_dir().join(format!("wirecal-journal-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("session.jsonl");
        let _ = std::fs::remove_file(&path);
        {
            let mut j = Journal::open(&path).unwrap();
            for e in &entries {
                j.append(e.clone()).unwrap();
            }
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().skip(1).collect();
        assert_eq!(lines.len(), entries.len());
        for (line, entry) in lines.iter().zip(entries) {
            let t: f64 = serde_json::from_str::<serde_json::Value>(line).unwrap()["t"]
                .as_f64()
                .unwrap();
            let record = serde_json::to_string(&Record { t, entry }).unwrap();
            assert_eq!(*line, record);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
