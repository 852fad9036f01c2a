//! The prompt prefixes' KV states on disk (`llm.prefix_cache`), so that a
//! worker that starts again — after a crash, a restart by the supervisor, or
//! the next test — is warm in milliseconds instead of evaluating every prefix
//! again (~1 s each for SmolLM2-135M on two cores, ~20 s for all of them).
//!
//! One file per rendered prefix, written by llama.cpp itself
//! (`llama_state_seq_save_file`: its own header, the prefix's tokens, the KV
//! state), named by a CRC-64 of what the state depends on — this module's
//! format, the llama.cpp bindings' version (`llama-cpp-sys-2` in Cargo.lock,
//! read by the build script), the model file (canonical path, length,
//! modification and change times, inode), the context size and the rendered
//! prefix text — so a changed model, library, context or prompt never finds
//! an old file. Those old files stay until [`prune`] removes them: when a
//! store is opened, the directory is cut back to `llm.prefix_cache_mb`,
//! least recently used first (a file's modification time is set when it is
//! loaded, so the states in use stay; an upgrade's or another prompt's are
//! the ones that go). Beside it a checksum file holds the KV
//! file's length and CRC-64: a file damaged on disk, or one whose writer died
//! half-way, fails the check and is computed again, never loaded. llama.cpp's
//! own loader checks the shape (layers, KV size) and the engine compares the
//! stored tokens with the prefix's, so a file from another llama.cpp build
//! that it cannot read is also computed again.
//!
//! Files are written to a temporary name (unique per process and save) and
//! renamed, so a reader sees a whole file or none; concurrent workers sharing
//! a directory at worst both compute the same prefix. Temporary files left by
//! a writer that died are removed when a store is opened an hour later.
//!
//! Hand-written because no crate does this: llama.cpp's state files are
//! opaque, and what makes one stale is ours to say.

use std::io::Write;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Bumped when what a file holds or how its name is made changes.
const FORMAT: &str = "hybridnav-prefix-kv-1";

const CRC: crc::Crc<u64, crc::Table<16>> = crc::Crc::<u64, crc::Table<16>>::new(&crc::CRC_64_XZ);

/// The llama.cpp bindings this worker was built with (build.rs).
const LLAMA_CPP: &str = env!("HYBRIDNAV_LLAMA_CPP_SYS_VERSION");

/// A temporary file older than this was left by a writer that died.
const STALE_TMP: Duration = Duration::from_secs(3600);

/// Makes temporary names unique within the process.
static SAVES: AtomicU64 = AtomicU64::new(0);

/// What went wrong with the store.
#[derive(Debug, thiserror::Error)]
pub enum PrefixStoreError {
    /// A file or the directory could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// llama.cpp could not write the state.
    #[error("llama.cpp could not save the state to {path}: {why}")]
    Save {
        /// The path.
        path: PathBuf,
        /// Why.
        why: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PrefixStoreError + '_ {
    move |source| PrefixStoreError::Io { path: path.to_path_buf(), source }
}

/// A directory of prefix states for one model and context size.
#[derive(Debug, Clone)]
pub struct PrefixStore {
    dir: PathBuf,
    identity: String,
}

impl PrefixStore {
    /// The store in `dir` (created if missing) for `model` run with a context
    /// of `context` tokens.
    pub fn open(dir: &Path, model: &Path, context: u32) -> Result<PrefixStore, PrefixStoreError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let canonical = model.canonicalize().map_err(io(model))?;
        let meta = std::fs::metadata(&canonical).map_err(io(model))?;
        // ctime too: a copy that keeps the modification time (`cp -p`) still
        // changes it.
        let identity = format!(
            "{FORMAT}\nllama-cpp-sys-2 {LLAMA_CPP}\n{}\nlen {} mtime {}.{} ctime {}.{} ino {}\nctx {context}\n",
            canonical.display(),
            meta.len(),
            meta.mtime(),
            meta.mtime_nsec(),
            meta.ctime(),
            meta.ctime_nsec(),
            meta.ino()
        );
        remove_stale_temporaries(dir);
        Ok(PrefixStore { dir: dir.to_path_buf(), identity })
    }

    /// The KV file and the checksum file of `rendered`.
    fn paths(&self, rendered: &str) -> (PathBuf, PathBuf) {
        let mut digest = CRC.digest();
        digest.update(self.identity.as_bytes());
        digest.update(rendered.as_bytes());
        let name = format!("{:016x}", digest.finalize());
        (self.dir.join(format!("{name}.kv")), self.dir.join(format!("{name}.sum")))
    }

    /// The KV file of `rendered`, if one is stored whole: its checksum file
    /// names its length and CRC-64 and the file has them.
    /// Marks it used ([`prune`] removes the least recently used first).
    pub fn verified(&self, rendered: &str) -> Option<PathBuf> {
        let (kv, sum) = self.paths(rendered);
        let expected = std::fs::read_to_string(&sum).ok()?;
        let bytes = std::fs::read(&kv).ok()?;
        if expected.trim() != checksum_line(&bytes) {
            return None;
        }
        // Best effort: a file that cannot be marked is only pruned sooner.
        let now = std::time::SystemTime::now();
        let _ = std::fs::File::options().write(true).open(&kv).and_then(|f| f.set_modified(now));
        Some(kv)
    }

    /// Stores the state of `rendered`: `write` writes it to the path it is
    /// given (llama.cpp's save), then the file is checksummed and moved into
    /// place.
    pub fn save(
        &self,
        rendered: &str,
        write: impl FnOnce(&Path) -> Result<(), String>,
    ) -> Result<PathBuf, PrefixStoreError> {
        let (kv, sum) = self.paths(rendered);
        let unique = format!("{}-{}", std::process::id(), SAVES.fetch_add(1, Ordering::Relaxed));
        let tmp = kv.with_extension(format!("kv.tmp-{unique}"));
        let sum_tmp = sum.with_extension(format!("sum.tmp-{unique}"));
        if let Err(why) = write(&tmp) {
            let _ = std::fs::remove_file(&tmp);
            return Err(PrefixStoreError::Save { path: tmp, why });
        }
        let result = (|| {
            let bytes = std::fs::read(&tmp).map_err(io(&tmp))?;
            let mut f = std::fs::File::create(&sum_tmp).map_err(io(&sum_tmp))?;
            writeln!(f, "{}", checksum_line(&bytes)).map_err(io(&sum_tmp))?;
            // The KV file first: a reader between the two renames sees the new
            // file with the old checksum, which fails, and computes again.
            std::fs::rename(&tmp, &kv).map_err(io(&kv))?;
            std::fs::rename(&sum_tmp, &sum).map_err(io(&sum))
        })();
        let _ = std::fs::remove_file(&tmp);
        let _ = std::fs::remove_file(&sum_tmp);
        result.map(|()| kv)
    }

    /// Removes what is stored for `rendered` (a file that would not load).
    pub fn discard(&self, rendered: &str) {
        remove_state(&self.paths(rendered).0);
    }
}

/// Removes a stored state: its checksum file first (a reader in between
/// then finds no whole state), then the KV file `kv`.
fn remove_state(kv: &Path) {
    let _ = std::fs::remove_file(kv.with_extension("sum"));
    let _ = std::fs::remove_file(kv);
}

/// What [`prune`] removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Pruned {
    /// Stored states removed (a KV file and its checksum file each).
    pub states: usize,
    /// Bytes they took.
    pub bytes: u64,
    /// Bytes the states left in the directory take.
    pub kept_bytes: u64,
}

/// Cuts the stored states in `dir` back to at most `max_bytes` (0: no
/// limit): keeps the most recently used — newest modification time of the
/// KV file, which [`PrefixStore::verified`] renews — while they fit, and
/// removes that one and every older. Checksum files without their KV file
/// are removed too. Only the store's own names (16 hex digits, `.kv` or
/// `.sum`) are touched. Files another worker is reading as they go cost it a
/// recomputation, nothing else (the engine compares what it loaded).
pub fn prune(dir: &Path, max_bytes: u64) -> Pruned {
    let Ok(entries) = std::fs::read_dir(dir) else { return Pruned::default() };
    let ours = |p: &Path| {
        p.file_stem()
            .and_then(|s| s.to_str())
            .is_some_and(|s| s.len() == 16 && s.bytes().all(|b| b.is_ascii_hexdigit()))
    };
    let mut states = Vec::new();
    for e in entries.flatten() {
        let path = e.path();
        if !ours(&path) {
            continue;
        }
        match path.extension().and_then(|x| x.to_str()) {
            Some("kv") => {
                let Ok(meta) = e.metadata() else { continue };
                let sum = path.with_extension("sum");
                let sum_len = std::fs::metadata(&sum).map_or(0, |m| m.len());
                let used = meta.modified().unwrap_or(std::time::UNIX_EPOCH);
                states.push((used, meta.len() + sum_len, path));
            }
            Some("sum") if !path.with_extension("kv").exists() => {
                let _ = std::fs::remove_file(&path);
            }
            _ => {}
        }
    }
    states.sort_by_key(|s| std::cmp::Reverse(s.0));
    let mut pruned = Pruned::default();
    let mut full = false;
    for (_, bytes, kv) in states {
        full = full || (max_bytes > 0 && pruned.kept_bytes + bytes > max_bytes);
        if !full {
            pruned.kept_bytes += bytes;
            continue;
        }
        remove_state(&kv);
        pruned.states += 1;
        pruned.bytes += bytes;
    }
    pruned
}

/// Removes the temporary files in `dir` that are older than [`STALE_TMP`].
fn remove_stale_temporaries(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let stale = e.metadata().ok().and_then(|m| m.modified().ok()).and_then(|t| t.elapsed().ok()) > Some(STALE_TMP);
        if e.file_name().to_string_lossy().contains(".tmp-") && stale {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

fn checksum_line(bytes: &[u8]) -> String {
    format!("{} {:016x}", bytes.len(), CRC.checksum(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store(dir: &Path, model: &Path, ctx: u32) -> PrefixStore {
        PrefixStore::open(dir, model, ctx).unwrap()
    }

    fn setup() -> (tempfile::TempDir, PathBuf) {
        let tmp = tempfile::tempdir().unwrap();
        let model = tmp.path().join("model.gguf");
        std::fs::write(&model, b"not really a model").unwrap();
        (tmp, model)
    }

    fn write_bytes(b: &'static [u8]) -> impl FnOnce(&Path) -> Result<(), String> {
        move |p| std::fs::write(p, b).map_err(|e| e.to_string())
    }

    #[test]
    fn a_saved_state_is_found_whole_and_only_for_its_prefix_model_and_context() {
        let (tmp, model) = setup();
        let s = store(&tmp.path().join("cache"), &model, 2048);
        assert_eq!(s.verified("prefix A"), None);
        let kv = s.save("prefix A", write_bytes(b"kv state of A")).unwrap();
        assert_eq!(s.verified("prefix A"), Some(kv.clone()));
        assert_eq!(std::fs::read(&kv).unwrap(), b"kv state of A");
        assert_eq!(s.verified("prefix B"), None);
        assert_eq!(store(&tmp.path().join("cache"), &model, 1024).verified("prefix A"), None, "other context");
        // The model file is written again, same length: its states are stale.
        std::fs::write(&model, b"not really a mode1").unwrap();
        assert_eq!(store(&tmp.path().join("cache"), &model, 2048).verified("prefix A"), None, "other model");
        // No temporary file is left behind.
        let names: Vec<_> =
            std::fs::read_dir(tmp.path().join("cache")).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn a_damaged_or_half_written_file_is_not_offered() {
        let (tmp, model) = setup();
        let s = store(tmp.path(), &model, 2048);
        let kv = s.save("p", write_bytes(b"0123456789")).unwrap();
        let mut bytes = std::fs::read(&kv).unwrap();
        bytes[3] ^= 0x40;
        std::fs::write(&kv, &bytes).unwrap();
        assert_eq!(s.verified("p"), None, "one bit flipped");
        std::fs::write(&kv, b"01234").unwrap();
        assert_eq!(s.verified("p"), None, "truncated");
        // Saved again, it is whole again; discarded, it is gone.
        s.save("p", write_bytes(b"0123456789")).unwrap();
        assert!(s.verified("p").is_some());
        s.discard("p");
        assert_eq!(s.verified("p"), None);
    }

    #[test]
    fn a_failed_save_leaves_nothing_and_says_why() {
        let (tmp, model) = setup();
        let s = store(tmp.path(), &model, 2048);
        let e = s
            .save("p", |p| {
                std::fs::write(p, b"half").unwrap();
                Err("disk full".into())
            })
            .unwrap_err();
        assert!(e.to_string().contains("disk full"), "{e}");
        assert_eq!(s.verified("p"), None);
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1, "only the model file");
    }

    /// Sets `path`'s modification time to `secs` seconds ago.
    fn aged(path: &Path, secs: u64) {
        let t = std::time::SystemTime::now() - Duration::from_secs(secs);
        std::fs::File::options().write(true).open(path).unwrap().set_modified(t).unwrap();
    }

    /// Saves three states, the first 300 s old, the second 200 s, the third 100 s.
    fn saved_oldest_first(s: &PrefixStore, states: [(&str, &'static [u8]); 3]) -> [PathBuf; 3] {
        let paths = states.map(|(prefix, bytes)| s.save(prefix, write_bytes(bytes)).unwrap());
        for (p, secs) in paths.iter().zip([300, 200, 100]) {
            aged(p, secs);
        }
        paths
    }

    #[test]
    fn pruning_keeps_the_most_recently_used_states_within_the_limit() {
        let (tmp, model) = setup();
        let dir = tmp.path().join("cache");
        let s = store(&dir, &model, 2048);
        // Written in the order A, B, C long ago; then A is loaded again.
        let [a, b, _] = saved_oldest_first(&s, [("A", &[1; 1000]), ("B", &[2; 1000]), ("C", &[3; 1000])]);
        assert!(s.verified("A").is_some());
        std::fs::write(dir.join("0123456789abcdef.sum"), b"orphan").unwrap();
        let each = std::fs::metadata(&a).unwrap().len() + std::fs::metadata(a.with_extension("sum")).unwrap().len();
        assert_eq!(prune(&dir, 0), Pruned { states: 0, bytes: 0, kept_bytes: 3 * each }, "no limit");
        assert!(!dir.join("0123456789abcdef.sum").exists(), "a checksum without its state goes");
        assert_eq!(prune(&dir, 2 * each + 10), Pruned { states: 1, bytes: each, kept_bytes: 2 * each });
        assert!(s.verified("A").is_some(), "the one just used stays");
        assert!(s.verified("C").is_some(), "the newest stays");
        assert!(
            s.verified("B").is_none() && !b.exists() && !b.with_extension("sum").exists(),
            "B was used longest ago"
        );
        assert_eq!(prune(&dir, 1).states, 2, "a limit below one state keeps none");
    }

    #[test]
    fn pruning_removes_everything_older_than_the_first_state_that_does_not_fit_and_nothing_foreign() {
        let (tmp, model) = setup();
        let dir = tmp.path().join("cache");
        let s = store(&dir, &model, 2048);
        let [old_small, big, new] =
            saved_oldest_first(&s, [("old", &[1; 100]), ("big", &[2; 5000]), ("new", &[3; 1000])]);
        let foreign = [dir.join("notes.sum"), dir.join("model.kv"), dir.join("0123.kv")];
        for f in &foreign {
            std::fs::write(f, b"not the store's").unwrap();
        }
        // Room for the newest and the old small one, not for the big one
        // between them: the small one is older than what did not fit, so it
        // goes too.
        let p = prune(&dir, 1300);
        assert_eq!(p.states, 2, "{p:?}");
        assert!(new.exists() && !big.exists() && !old_small.exists());
        assert!(foreign.iter().all(|f| f.exists()), "only the store's own names are touched");
    }

    #[test]
    fn a_writer_that_died_leaves_temporaries_that_a_later_open_removes() {
        let (tmp, model) = setup();
        let dir = tmp.path().join("cache");
        let s = store(&dir, &model, 2048);
        s.save("p", write_bytes(b"whole")).unwrap();
        let (old, fresh) = (dir.join("0123.kv.tmp-1-0"), dir.join("0123.kv.tmp-2-0"));
        std::fs::write(&old, b"half").unwrap();
        std::fs::write(&fresh, b"being written").unwrap();
        aged(&old, 7200);
        let s = store(&dir, &model, 2048);
        assert!(!old.exists(), "a stale temporary is removed");
        assert!(fresh.exists(), "one another writer may still be writing is kept");
        assert!(s.verified("p").is_some(), "stored states are kept");
    }
}
