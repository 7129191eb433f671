//! A folder watcher for C-arms (or PACS gateways) that export DICOM files instead of pushing
//! them: it polls a directory and reads each new file once it is complete.
//!
//! Rules:
//! * **complete**: a file is taken once its size and modification time are the same on two
//!   consecutive [`FolderWatcher::poll`]s (a writer still appending changes them). Names
//!   starting with `.` or ending in `.part`, `.tmp` or `.partial` are ignored, so a writer that
//!   writes under a temporary name and renames the file into place is taken after the rename
//!   (two polls later, like any other file);
//! * **once**: each path is read once (kept in a set; a file later replaced under the same name
//!   is not read again — exporters use the SOP instance UID as the name);
//! * **errors**: a file that is not a usable X-ray DICOM gives a [`WatchError`] naming the file
//!   and the watcher goes on with the others; an unreadable directory is an error of the
//!   poll itself.
//!
//! Files are visited in name order (deterministic). Polling only, no extra crate: the
//! directories are small and the poll period (e.g. 200 ms) is far below an image's latency.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime};

use super::scp::ScpEvent;

use super::{DicomError, MAX_DATASET_LEN, ReceivedImage, check_lengths, decode_dataset};

/// A failure of the watcher or of one file.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    /// The watched directory cannot be listed.
    #[error("cannot list the watched folder {dir}: {source}")]
    Dir {
        /// The folder.
        dir: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A file cannot be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A file is not a DICOM Part 10 file (no `DICM` at byte 128, or a broken meta group).
    #[error("{path} is not a DICOM file: {reason}")]
    NotDicom {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A file is DICOM but not a usable X-ray image (its [`DicomError`] names the file).
    #[error(transparent)]
    Image(#[from] DicomError),
}

/// A polling folder watcher (module docs).
#[derive(Debug)]
pub struct FolderWatcher {
    dir: PathBuf,
    taken: BTreeSet<PathBuf>,
    seen: BTreeMap<PathBuf, (u64, Option<SystemTime>)>,
}

fn ignored(name: &str) -> bool {
    name.starts_with('.') || [".part", ".tmp", ".partial"].iter().any(|s| name.ends_with(s))
}

impl FolderWatcher {
    /// Watches `dir` (which must exist when polled).
    #[must_use]
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self {
            dir: dir.into(),
            taken: BTreeSet::new(),
            seen: BTreeMap::new(),
        }
    }

    /// Lists the folder and reads every file that has become complete since the last poll,
    /// in name order.
    ///
    /// # Errors
    /// [`WatchError::Dir`] when the folder cannot be listed (the watcher keeps its state and
    /// can be polled again); per-file failures are items of the returned list.
    pub fn poll(&mut self) -> Result<Vec<Result<ReceivedImage, WatchError>>, WatchError> {
        let entries = fs::read_dir(&self.dir).map_err(|source| WatchError::Dir {
            dir: self.dir.clone(),
            source,
        })?;
        let mut now: BTreeMap<PathBuf, (u64, Option<SystemTime>)> = BTreeMap::new();
        for e in entries.flatten() {
            let path = e.path();
            let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            if ignored(name) || self.taken.contains(&path) {
                continue;
            }
            let Ok(meta) = e.metadata() else { continue };
            if !meta.is_file() {
                continue;
            }
            now.insert(path, (meta.len(), meta.modified().ok()));
        }
        let mut out = Vec::new();
        for (path, stamp) in &now {
            if stamp.0 > 0 && self.seen.get(path) == Some(stamp) {
                self.taken.insert(path.clone());
                out.push(read_file(path));
            }
        }
        for p in &self.taken {
            now.remove(p);
        }
        self.seen = now;
        Ok(out)
    }

    /// How many files have been taken (read, successfully or not).
    #[must_use]
    pub fn taken(&self) -> usize {
        self.taken.len()
    }
}

/// A [`FolderWatcher`] polling on its own thread and sending what it picks up as
/// [`ScpEvent`]s (so that a [`PushCarm`](super::push::PushCarm) reads exported files as it
/// reads pushed images): an image is [`ScpEvent::Stored`], a bad file [`ScpEvent::Refused`]
/// (its [`WatchError`] as a [`DicomError`] naming the file). An unlistable folder is retried
/// at the next poll. Dropping the handle (or [`WatcherThread::stop`]) stops and joins it.
#[derive(Debug)]
pub struct WatcherThread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl WatcherThread {
    /// Polls `dir` every `period` on a new thread, sending to `events`.
    ///
    /// # Errors
    /// The thread cannot be started.
    pub fn spawn(dir: impl Into<PathBuf>, period: Duration, events: Sender<ScpEvent>) -> std::io::Result<Self> {
        let mut watcher = FolderWatcher::new(dir);
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("dicom-watcher".into())
            .spawn(move || {
                while !flag.load(Ordering::SeqCst) {
                    if let Ok(found) = watcher.poll() {
                        for r in found {
                            let event = match r {
                                Ok(image) => ScpEvent::Stored {
                                    image: Box::new(image),
                                    calling_ae: "folder".to_owned(),
                                },
                                Err(e) => ScpEvent::Refused {
                                    sop_instance_uid: String::new(),
                                    error: e.into_dicom(),
                                },
                            };
                            if events.send(event).is_err() {
                                return;
                            }
                        }
                    }
                    std::thread::sleep(period);
                }
            })?;
        Ok(Self {
            stop,
            handle: Some(handle),
        })
    }

    /// Stops the thread and joins it.
    pub fn stop(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for WatcherThread {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

impl WatchError {
    /// This failure as a [`DicomError`] (an unreadable or non-DICOM file is
    /// [`DicomError::Unreadable`] naming the file).
    #[must_use]
    pub fn into_dicom(self) -> DicomError {
        match self {
            WatchError::Image(e) => e,
            other => {
                let origin = match &other {
                    WatchError::Dir { dir, .. } => dir.display().to_string(),
                    WatchError::Io { path, .. } | WatchError::NotDicom { path, .. } => path.display().to_string(),
                    WatchError::Image(_) => String::new(),
                };
                DicomError::Unreadable {
                    origin,
                    reason: other.to_string(),
                }
            }
        }
    }
}

/// Reads one DICOM Part 10 file (uncompressed, little endian) into an image.
///
/// # Errors
/// [`WatchError`] naming the file.
pub fn read_file(path: &Path) -> Result<ReceivedImage, WatchError> {
    let io = |source| WatchError::Io {
        path: path.to_path_buf(),
        source,
    };
    let not = |reason: String| WatchError::NotDicom {
        path: path.to_path_buf(),
        reason,
    };
    let mut bytes = Vec::new();
    fs::File::open(path)
        .map_err(io)?
        .take(MAX_DATASET_LEN as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() > MAX_DATASET_LEN {
        return Err(not(format!("larger than the {MAX_DATASET_LEN}-byte cap")));
    }
    read_part10(&bytes, path)
}

/// Reads the bytes of a DICOM Part 10 file (128-byte preamble, `DICM`, the file meta group,
/// then the dataset; uncompressed, little endian) into an image; `path` names it in errors.
///
/// # Errors
/// [`WatchError::NotDicom`] for a broken preamble or meta group, [`WatchError::Image`] for a
/// dataset that is not a usable X-ray image.
pub fn read_part10(bytes: &[u8], path: &Path) -> Result<ReceivedImage, WatchError> {
    let not = |reason: String| WatchError::NotDicom {
        path: path.to_path_buf(),
        reason,
    };
    if bytes.len() > MAX_DATASET_LEN {
        return Err(not(format!("larger than the {MAX_DATASET_LEN}-byte cap")));
    }
    if bytes.len() < 144 || &bytes[128..132] != b"DICM" {
        return Err(not("no DICM magic at byte 128".to_owned()));
    }
    // (0002,0000) UL: tag 4 + "UL" + u16 length + u32 value = 12 bytes.
    let head = &bytes[132..144];
    if head[..6] != [2, 0, 0, 0, b'U', b'L'] {
        return Err(not("the meta group does not start with (0002,0000) UL".to_owned()));
    }
    let group_len = u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as usize;
    let meta_end = 144usize
        .checked_add(group_len)
        .filter(|e| *e <= bytes.len())
        .ok_or_else(|| not(format!("meta group length {group_len} runs past the end")))?;
    check_lengths(&bytes[144..meta_end], true).map_err(|r| not(format!("meta group: {r}")))?;
    let meta =
        dicom_object::FileMetaTable::from_reader(&bytes[128..meta_end]).map_err(|e| not(format!("meta group: {e}")))?;
    let ts = meta.transfer_syntax().trim_end_matches(['\0', ' ']).to_owned();
    let origin = path.display().to_string();
    Ok(decode_dataset(&bytes[meta_end..], &ts, &origin, None)?)
}

#[cfg(test)]
mod tests {
    use std::fs;
    use std::path::PathBuf;

    use dicom_object::FileMetaTableBuilder;

    use super::{FolderWatcher, WatchError};
    use crate::dicom::test_data::xa_object;
    use crate::dicom::{EXPLICIT_VR_LE, XA_IMAGE_STORAGE};

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("foramen-watch-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).expect("temp dir");
        d
    }

    fn write_xa(path: &std::path::Path, instance: &str) {
        xa_object(XA_IMAGE_STORAGE, instance)
            .with_meta(FileMetaTableBuilder::new().transfer_syntax(EXPLICIT_VR_LE))
            .expect("meta")
            .write_to_file(path)
            .expect("write");
    }

    #[test]
    fn a_file_is_taken_once_after_two_stable_polls() {
        let d = temp_dir("stable");
        let mut w = FolderWatcher::new(&d);
        write_xa(&d.join("a.dcm"), "2.25.1");
        assert!(
            w.poll().expect("poll").is_empty(),
            "first sighting: not yet known complete"
        );
        let got = w.poll().expect("poll");
        assert_eq!(got.len(), 1);
        let img = got.into_iter().next().expect("one").expect("reads");
        assert_eq!(img.sop_instance_uid, "2.25.1");
        assert_eq!(img.xray.geometry.sdd_mm, 1020.0);
        assert!(w.poll().expect("poll").is_empty(), "each file once");
        assert_eq!(w.taken(), 1);
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn a_growing_file_waits_and_a_renamed_one_is_taken() {
        let d = temp_dir("grow");
        let mut w = FolderWatcher::new(&d);
        let full = d.join("src.bin");
        write_xa(&full, "2.25.2");
        let bytes = fs::read(&full).expect("read");
        fs::remove_file(&full).expect("rm");
        let growing = d.join("b.dcm");
        fs::write(&growing, &bytes[..200]).expect("write");
        assert!(w.poll().expect("poll").is_empty());
        fs::write(&growing, &bytes[..400]).expect("grow");
        assert!(w.poll().expect("poll").is_empty(), "size changed: still being written");
        fs::write(&growing, &bytes).expect("complete");
        assert!(w.poll().expect("poll").is_empty());
        let got = w.poll().expect("poll");
        assert_eq!(got.len(), 1);
        assert!(got[0].is_ok(), "{:?}", got[0]);
        // Written under a temporary name: ignored until renamed.
        let tmp = d.join("c.dcm.part");
        fs::write(&tmp, &bytes).expect("write");
        assert!(w.poll().expect("poll").is_empty());
        assert!(w.poll().expect("poll").is_empty(), "temporary names are ignored");
        fs::rename(&tmp, d.join("c.dcm")).expect("rename");
        assert!(w.poll().expect("poll").is_empty());
        assert_eq!(w.poll().expect("poll").len(), 1);
        let _ = fs::remove_dir_all(&d);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 400, ..Default::default() })]
        #[test]
        fn fuzz_part10_never_panics(bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..600)) {
            let _ = super::read_part10(&bytes, std::path::Path::new("fuzz.dcm"));
        }

        #[test]
        fn fuzz_part10_mutated_never_panics(at in 0usize..10_000, v in proptest::prelude::any::<u8>(), cut in 0usize..600) {
            let mut b = Vec::new();
            xa_object(XA_IMAGE_STORAGE, "2.25.9")
                .with_meta(FileMetaTableBuilder::new().transfer_syntax(EXPLICIT_VR_LE))
                .expect("meta")
                .write_all(&mut b)
                .expect("write");
            let n = b.len();
            b[at % n] = v;
            b.truncate(n - cut % n);
            let _ = super::read_part10(&b, std::path::Path::new("mutated.dcm"));
        }
    }

    #[test]
    fn the_watcher_thread_feeds_the_push_carm() {
        use crate::Carm;
        use crate::dicom::push::PushCarm;
        use foramen_controller::event::ImageKind;
        let d = temp_dir("thread");
        let (tx, rx) = std::sync::mpsc::channel();
        let (ptx, _prx) = std::sync::mpsc::channel();
        let mut carm = PushCarm::new(rx, ptx);
        let w = super::WatcherThread::spawn(&d, std::time::Duration::from_millis(10), tx).expect("spawn");
        let req = crate::ImageRequest {
            request_id: 3,
            view: 0,
            kind: ImageKind::Spine,
        };
        carm.request_image(0, &req).expect("request");
        fs::write(d.join("a-bad.dcm"), b"nope").expect("write");
        write_xa(&d.join("b.dcm"), "2.25.4");
        let t0 = std::time::Instant::now();
        let e = loop {
            match carm.poll_image(1) {
                Err(e) => break e,
                Ok(None) => {
                    assert!(t0.elapsed().as_secs() < 10, "nothing picked up");
                    std::thread::sleep(std::time::Duration::from_millis(5));
                }
                Ok(Some(i)) => panic!("the bad file came first in name order: {:?}", i.arrived),
            }
        };
        assert!(e.to_string().contains("a-bad.dcm"), "{e}");
        carm.request_image(2, &crate::ImageRequest { request_id: 4, ..req })
            .expect("request");
        let img = loop {
            if let Some(i) = carm.poll_image(3).expect("poll") {
                break i;
            }
            assert!(t0.elapsed().as_secs() < 10, "no image");
            std::thread::sleep(std::time::Duration::from_millis(5));
        };
        assert_eq!(img.arrived.request_id, 4);
        assert_eq!(img.geometry.expect("geometry").sdd_mm, 1020.0);
        w.stop();
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn a_bad_file_is_an_error_naming_it_and_the_watcher_goes_on() {
        let d = temp_dir("bad");
        let mut w = FolderWatcher::new(&d);
        fs::write(d.join("junk.dcm"), b"not dicom at all").expect("write");
        let mut forged = vec![0u8; 128];
        forged.extend_from_slice(b"DICM");
        forged.extend_from_slice(&[2, 0, 0, 0, b'U', b'L', 4, 0, 0xFF, 0xFF, 0xFF, 0x7F]);
        fs::write(d.join("forged.dcm"), &forged).expect("write");
        write_xa(&d.join("z.dcm"), "2.25.3");
        w.poll().expect("poll");
        let got = w.poll().expect("poll");
        assert_eq!(got.len(), 3);
        let e = got[1].as_ref().expect_err("junk");
        assert!(
            matches!(e, WatchError::NotDicom { .. }) && e.to_string().contains("junk.dcm"),
            "{e}"
        );
        let e = got[0].as_ref().expect_err("forged");
        assert!(
            e.to_string().contains("forged.dcm") && e.to_string().contains("meta group length"),
            "{e}"
        );
        assert_eq!(got[2].as_ref().expect("good").sop_instance_uid, "2.25.3");
        let gone = FolderWatcher::new(d.join("missing")).poll();
        assert!(matches!(gone, Err(WatchError::Dir { .. })));
        let _ = fs::remove_dir_all(&d);
    }
}
