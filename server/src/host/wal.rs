//! The write-ahead log: append-only segment files of checksummed records.
//!
//! A segment is `<first lsn, 20 digits>.wal`: the 8-byte magic `DICEWAL1`, then records
//! `len: u32 | crc32: u32 | lsn: u64 | kind: u8 | payload[len]` (little-endian), the CRC
//! over `lsn | kind | payload`. Log sequence numbers (lsn) count records from 0 without
//! gaps, across segments. [`Wal::recover`] reads every segment in order and stops at the
//! first damage (a torn or corrupt record, a wrong lsn): it reports the file and offset,
//! truncates that segment there and moves any later segment aside (`*.damaged`), so the
//! log keeps everything before the damage and appends continue cleanly after it.

use super::durable::FsyncPolicy;
use crate::error::{DiceError, Result};
use std::fs::{File, OpenOptions};
use std::io::{BufReader, Read, Write};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"DICEWAL1";
const HEADER: usize = 4 + 4 + 8 + 1;
/// Largest record payload accepted on read (a corrupt length must not allocate gigabytes).
const MAX_RECORD: usize = 1 << 30;

/// Called per record on recovery with (lsn, kind, payload); an error aborts recovery.
pub type RecordFn<'a> = dyn FnMut(u64, u8, &[u8]) -> Result<()> + 'a;

/// Settings of one log.
#[derive(Debug, Clone, Copy)]
pub struct WalOptions {
    /// When appends reach the disk.
    pub fsync: FsyncPolicy,
    /// Roll to a new segment past this size.
    pub segment_bytes: u64,
}

/// Where recovery stopped early.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Damage {
    /// The damaged segment.
    pub file: PathBuf,
    /// Byte offset of the first bad record.
    pub offset: u64,
    /// What is wrong.
    pub reason: String,
    /// Later segments moved aside (renamed to `*.damaged`).
    pub moved_aside: Vec<PathBuf>,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} at byte {}: {}; kept every record before it",
            self.file.display(),
            self.offset,
            self.reason
        )?;
        if !self.moved_aside.is_empty() {
            write!(
                f,
                ", moved {} later segment(s) aside",
                self.moved_aside.len()
            )?;
        }
        Ok(())
    }
}

/// What [`Wal::recover`] found.
#[derive(Debug, Clone)]
pub struct Recovered {
    /// Records handed to the callback (lsn at or past `from`).
    pub applied: u64,
    /// The lsn the next append gets.
    pub next_lsn: u64,
    /// The damage that ended recovery, if any.
    pub damage: Option<Damage>,
}

/// An open log, appending to its newest segment.
#[derive(Debug)]
pub struct Wal {
    dir: PathBuf,
    opts: WalOptions,
    file: File,
    path: PathBuf,
    len: u64,
    next_lsn: u64,
    unsynced: bool,
}

fn segment_name(first_lsn: u64) -> String {
    format!("{first_lsn:020}.wal")
}

/// The entries of `dir` with their file names (none when `dir` does not exist).
pub(super) fn dir_entries(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(DiceError::io(dir, e)),
    };
    rd.map(|entry| {
        let entry = entry.map_err(|e| DiceError::io(dir, e))?;
        Ok((
            entry.file_name().to_string_lossy().to_string(),
            entry.path(),
        ))
    })
    .collect()
}

/// The segments of `dir`, by first lsn.
pub fn segments(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out: Vec<(u64, PathBuf)> = dir_entries(dir)?
        .into_iter()
        .filter_map(|(name, path)| Some((name.strip_suffix(".wal")?.parse().ok()?, path)))
        .collect();
    out.sort();
    Ok(out)
}

fn crc(lsn: u64, kind: u8, payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&lsn.to_le_bytes());
    h.update(&[kind]);
    h.update(payload);
    h.finalize()
}

/// Fills `buf` from `r`; returns how many bytes came before EOF.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// Reads one segment, calling `f` per valid record; returns the offset and reason of the
/// first damage, or `None` if the segment ends cleanly.
fn scan_segment(
    path: &Path,
    expect_lsn: &mut u64,
    f: &mut RecordFn<'_>,
) -> Result<Option<(u64, String)>> {
    let mut r = BufReader::new(File::open(path).map_err(|e| DiceError::io(path, e))?);
    let mut magic = [0u8; 8];
    let got = read_full(&mut r, &mut magic).map_err(|e| DiceError::io(path, e))?;
    if got < 8 || &magic != MAGIC {
        return Ok(Some((0, format!("bad segment header {:?}", &magic[..got]))));
    }
    let mut offset = 8u64;
    let mut payload = Vec::new();
    loop {
        let mut head = [0u8; HEADER];
        let got = read_full(&mut r, &mut head).map_err(|e| DiceError::io(path, e))?;
        if got == 0 {
            return Ok(None);
        }
        if got < HEADER {
            return Ok(Some((
                offset,
                format!("torn record header ({got} of {HEADER} bytes)"),
            )));
        }
        let len = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let sum = u32::from_le_bytes([head[4], head[5], head[6], head[7]]);
        let mut lsn_b = [0u8; 8];
        lsn_b.copy_from_slice(&head[8..16]);
        let lsn = u64::from_le_bytes(lsn_b);
        let kind = head[16];
        if len > MAX_RECORD {
            return Ok(Some((
                offset,
                format!("record length {len} exceeds {MAX_RECORD}"),
            )));
        }
        payload.resize(len, 0);
        let got = read_full(&mut r, &mut payload).map_err(|e| DiceError::io(path, e))?;
        if got < len {
            return Ok(Some((
                offset,
                format!("torn record (payload {got} of {len} bytes)"),
            )));
        }
        if crc(lsn, kind, &payload) != sum {
            return Ok(Some((offset, "checksum mismatch".to_string())));
        }
        if lsn != *expect_lsn {
            return Ok(Some((
                offset,
                format!("lsn {lsn} where {} was expected", *expect_lsn),
            )));
        }
        f(lsn, kind, &payload)?;
        *expect_lsn += 1;
        offset += (HEADER + len) as u64;
    }
}

fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| DiceError::io(dir, e))
}

impl Wal {
    /// Reads the log in `dir` (created if missing), calling `apply` for every record with
    /// lsn >= `from`, repairs any damage as described in the module docs, and opens the log
    /// for appending. An error from `apply` aborts recovery.
    pub fn recover(
        dir: &Path,
        from: u64,
        opts: WalOptions,
        apply: &mut RecordFn<'_>,
    ) -> Result<(Self, Recovered)> {
        std::fs::create_dir_all(dir).map_err(|e| DiceError::io(dir, e))?;
        let segs = segments(dir)?;
        // Segments start at the oldest kept snapshot (older ones are pruned), so the first
        // segment's first lsn is where counting starts; one that starts after `from` has
        // lost records the snapshot needs.
        let mut expect = segs.first().map_or(from, |(lsn, _)| *lsn);
        if expect > from {
            return Err(DiceError::Corrupt {
                path: segs[0].1.display().to_string(),
                reason: format!(
                    "the log starts at lsn {expect} but the snapshot needs it from lsn {from}"
                ),
            });
        }
        let mut applied = 0u64;
        let mut damage = None;
        let mut last: Option<(u64, PathBuf)> = None;
        for (i, (first, path)) in segs.iter().enumerate() {
            if *first != expect {
                damage = Some((
                    i,
                    0,
                    format!("segment starts at lsn {first}, expected {expect}"),
                ));
                break;
            }
            let mut cb = |lsn: u64, kind: u8, payload: &[u8]| {
                if lsn >= from {
                    applied += 1;
                    apply(lsn, kind, payload)
                } else {
                    Ok(())
                }
            };
            if let Some((offset, reason)) = scan_segment(path, &mut expect, &mut cb)? {
                damage = Some((i, offset, reason));
                break;
            }
            last = Some((*first, path.clone()));
        }
        let damage = match damage {
            None => None,
            Some((i, offset, reason)) => {
                let (_, path) = &segs[i];
                let mut moved_aside = Vec::new();
                for (_, later) in &segs[i + 1..] {
                    let aside = later.with_extension("wal.damaged");
                    std::fs::rename(later, &aside).map_err(|e| DiceError::io(later, e))?;
                    moved_aside.push(aside);
                }
                if offset <= MAGIC.len() as u64 {
                    // Nothing valid in this segment: move it aside too, appends start fresh.
                    let aside = path.with_extension("wal.damaged");
                    std::fs::rename(path, &aside).map_err(|e| DiceError::io(path, e))?;
                } else {
                    let f = OpenOptions::new()
                        .write(true)
                        .open(path)
                        .map_err(|e| DiceError::io(path, e))?;
                    f.set_len(offset).map_err(|e| DiceError::io(path, e))?;
                    f.sync_all().map_err(|e| DiceError::io(path, e))?;
                    last = Some((segs[i].0, path.clone()));
                }
                Some(Damage {
                    file: path.clone(),
                    offset,
                    reason,
                    moved_aside,
                })
            }
        };
        let wal = match last {
            // The snapshot covers everything below `from`: a log that ends earlier (its
            // tail lost or damaged) continues at `from` in a fresh segment.
            _ if expect < from => {
                tracing::warn!(
                    "{}: the log ends at lsn {expect}, before the snapshot's {from}; \
                     continuing at {from}",
                    dir.display()
                );
                expect = from;
                Self::create_segment(dir, opts, from)?
            }
            Some((_, path)) => {
                let file = OpenOptions::new()
                    .append(true)
                    .open(&path)
                    .map_err(|e| DiceError::io(&path, e))?;
                let len = file.metadata().map_err(|e| DiceError::io(&path, e))?.len();
                Self {
                    dir: dir.to_path_buf(),
                    opts,
                    file,
                    path,
                    len,
                    next_lsn: expect,
                    unsynced: false,
                }
            }
            None => Self::create_segment(dir, opts, expect)?,
        };
        Ok((
            wal,
            Recovered {
                applied,
                next_lsn: expect,
                damage,
            },
        ))
    }

    fn create_segment(dir: &Path, opts: WalOptions, first_lsn: u64) -> Result<Self> {
        let path = dir.join(segment_name(first_lsn));
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(true)
            .write(true)
            .open(&path)
            .map_err(|e| DiceError::io(&path, e))?;
        file.write_all(MAGIC).map_err(|e| DiceError::io(&path, e))?;
        if opts.fsync != FsyncPolicy::Never {
            file.sync_all().map_err(|e| DiceError::io(&path, e))?;
            sync_dir(dir)?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            opts,
            file,
            path,
            len: MAGIC.len() as u64,
            next_lsn: first_lsn,
            unsynced: false,
        })
    }

    /// The lsn the next append gets (= records written so far).
    pub fn next_lsn(&self) -> u64 {
        self.next_lsn
    }

    /// Appends one record; with `fsync = always` it is on disk when this returns. Returns
    /// its lsn. A failed write leaves the log as it was (the partial record is cut off).
    pub fn append(&mut self, kind: u8, payload: &[u8]) -> Result<u64> {
        if payload.len() > MAX_RECORD {
            return Err(DiceError::ResourceExhausted(format!(
                "a log record of {} bytes exceeds {MAX_RECORD}",
                payload.len()
            )));
        }
        if self.len > MAGIC.len() as u64
            && self.len + payload.len() as u64 > self.opts.segment_bytes
        {
            self.sync()?;
            *self = Self::create_segment(&self.dir, self.opts, self.next_lsn)?;
        }
        let lsn = self.next_lsn;
        let mut rec = Vec::with_capacity(HEADER + payload.len());
        rec.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        rec.extend_from_slice(&crc(lsn, kind, payload).to_le_bytes());
        rec.extend_from_slice(&lsn.to_le_bytes());
        rec.push(kind);
        rec.extend_from_slice(payload);
        if let Err(e) = self.file.write_all(&rec) {
            let _ = self.file.set_len(self.len);
            return Err(DiceError::io(&self.path, e));
        }
        self.len += rec.len() as u64;
        self.next_lsn += 1;
        self.unsynced = true;
        if self.opts.fsync == FsyncPolicy::Always {
            self.sync()?;
        }
        Ok(lsn)
    }

    /// Flushes appended records to the disk (a no-op when nothing is pending).
    pub fn sync(&mut self) -> Result<()> {
        if self.unsynced && self.opts.fsync != FsyncPolicy::Never {
            self.file
                .sync_data()
                .map_err(|e| DiceError::io(&self.path, e))?;
        }
        self.unsynced = false;
        Ok(())
    }

    /// Deletes segments holding only records below `lsn` (covered by a snapshot).
    pub fn prune_before(&self, lsn: u64) -> Result<usize> {
        let segs = segments(&self.dir)?;
        let mut removed = 0;
        for pair in segs.windows(2) {
            let ((_, path), (next_first, _)) = (&pair[0], &pair[1]);
            if *next_first <= lsn && *path != self.path {
                std::fs::remove_file(path).map_err(|e| DiceError::io(path, e))?;
                removed += 1;
            }
        }
        Ok(removed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(segment_bytes: u64) -> WalOptions {
        WalOptions {
            fsync: FsyncPolicy::Never,
            segment_bytes,
        }
    }

    fn read_all(dir: &Path, from: u64) -> (Vec<(u64, u8, Vec<u8>)>, Recovered) {
        let mut got = Vec::new();
        let (_, rec) = Wal::recover(dir, from, opts(1 << 20), &mut |l, k, p| {
            got.push((l, k, p.to_vec()));
            Ok(())
        })
        .unwrap();
        (got, rec)
    }

    #[test]
    fn records_round_trip_across_segments_and_appends_resume() {
        let dir = tempfile::tempdir().unwrap();
        let (mut wal, rec) =
            Wal::recover(dir.path(), 0, opts(4096), &mut |_, _, _| Ok(())).unwrap();
        assert_eq!((rec.applied, rec.next_lsn), (0, 0));
        for i in 0..50u64 {
            assert_eq!(wal.append((i % 3) as u8, &vec![i as u8; 300]).unwrap(), i);
        }
        drop(wal);
        assert!(segments(dir.path()).unwrap().len() > 1);
        let (got, rec) = read_all(dir.path(), 20);
        assert_eq!(rec.next_lsn, 50);
        assert!(rec.damage.is_none());
        assert_eq!(got.len(), 30);
        assert_eq!(got[0], (20, 2, vec![20u8; 300]));
        let (mut wal, _) = Wal::recover(dir.path(), 50, opts(4096), &mut |_, _, _| Ok(())).unwrap();
        assert_eq!(wal.append(7, b"next").unwrap(), 50);
        let removed = wal.prune_before(40).unwrap();
        assert!(removed > 0);
        let (got, _) = read_all(dir.path(), 40);
        assert_eq!(got.first().map(|g| g.0), Some(40));
        assert_eq!(got.last().map(|g| g.0), Some(50));
    }

    #[test]
    fn a_torn_tail_is_cut_off_and_a_flipped_byte_stops_recovery_there() {
        let dir = tempfile::tempdir().unwrap();
        let (mut wal, _) =
            Wal::recover(dir.path(), 0, opts(1 << 20), &mut |_, _, _| Ok(())).unwrap();
        for i in 0..10u8 {
            wal.append(1, &[i; 100]).unwrap();
        }
        let path = wal.path.clone();
        drop(wal);
        // Torn tail: half of the last record.
        let len = std::fs::metadata(&path).unwrap().len();
        OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(len - 50)
            .unwrap();
        let (got, rec) = read_all(dir.path(), 0);
        assert_eq!(got.len(), 9);
        let d = rec.damage.unwrap();
        assert_eq!(d.file, path);
        assert!(d.reason.contains("torn"), "{}", d.reason);
        // The repaired log appends lsn 9 next, and reads back clean.
        let (mut wal, rec) =
            Wal::recover(dir.path(), 0, opts(1 << 20), &mut |_, _, _| Ok(())).unwrap();
        assert!(rec.damage.is_none());
        assert_eq!(wal.append(1, &[9; 100]).unwrap(), 9);
        drop(wal);
        // A flipped byte in record 4's payload: records 0-3 survive.
        let mut bytes = std::fs::read(&path).unwrap();
        let at = 8 + 4 * (HEADER + 100) + HEADER + 10;
        bytes[at] ^= 0xFF;
        std::fs::write(&path, &bytes).unwrap();
        let (got, rec) = read_all(dir.path(), 0);
        assert_eq!(got.len(), 4);
        let d = rec.damage.unwrap();
        assert!(d.reason.contains("checksum"), "{}", d.reason);
        assert_eq!(d.offset, (8 + 4 * (HEADER + 100)) as u64);
        assert!(d.to_string().contains(&path.display().to_string()));
    }
}
