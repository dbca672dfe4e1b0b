//! The evaluated prompt prefix, kept between runs.
//!
//! Evaluating the instructions and examples every prompt starts with takes seconds on a laptop
//! CPU; their state in llama.cpp's KV cache is the same every time the same build runs the same
//! model, adapter and text. So the runtime saves sequence 0's state (llama.cpp's state file:
//! the tokens, then their keys and values) in the user's cache folder once it is evaluated, and
//! a later start loads it instead of evaluating again — and after the first answer, the state of
//! the instructions with that turn's scene, which a chat started again in the same home reuses
//! for its first request too.
//!
//! A file is used only when everything that shapes the state matches: its name is a hash of the
//! program build, the model and adapter files (path, size, modification time), the context
//! settings and the prefix text itself; a checksum beside it covers the whole file, and the tokens
//! llama.cpp reads back must be the ones the prompt starts with. Anything else (a missing,
//! truncated, stale or foreign file) is evaluated afresh and saved again, never loaded.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use llama_cpp_2::context::LlamaContext;
use llama_cpp_2::token::LlamaToken;

/// Files kept per folder: the newest ones (another model, adapter or prompt book each have one).
const KEEP: usize = 6;

/// Where one prefix's state lives, and what it must match.
#[derive(Debug, Clone)]
pub struct PrefixStore {
    dir: PathBuf,
    key: String,
}

/// A saved state that passed its checks: how many of its tokens are the reusable instructions
/// (`cut`) and how many more are the scene evaluated after them (up to `scene_cut`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Saved {
    pub tokens: Vec<LlamaToken>,
    pub cut: usize,
    pub scene_cut: usize,
}

/// What a file's identity is made of: path, size and modification time (a changed file has
/// another).
pub fn file_identity(path: &Path) -> String {
    let canonical = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    match std::fs::metadata(path) {
        Ok(m) => {
            let modified = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            format!("{} {} {modified}", canonical.display(), m.len())
        }
        Err(_) => format!("{} missing", canonical.display()),
    }
}

impl PrefixStore {
    /// The store for the state that `parts` (everything the state depends on, the prefix text
    /// included) determine, in `dir`.
    pub fn new(dir: &Path, parts: &[String]) -> PrefixStore {
        use sha2::Digest;
        let mut h = sha2::Sha256::new();
        h.update(b"inteliplan prefix state 1\0");
        for p in parts {
            h.update((p.len() as u64).to_le_bytes());
            h.update(p.as_bytes());
        }
        let key: String = h.finalize()[..16]
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        PrefixStore {
            dir: dir.to_path_buf(),
            key,
        }
    }

    fn state_path(&self) -> PathBuf {
        self.dir.join(format!("{}.state", self.key))
    }

    fn check_path(&self) -> PathBuf {
        self.dir.join(format!("{}.check", self.key))
    }

    /// The saved state's file and cuts when both files are there and the checksum holds.
    fn checked(&self) -> Result<(PathBuf, usize, usize), String> {
        let check = std::fs::read_to_string(self.check_path()).map_err(|e| e.to_string())?;
        let field = |name: &str| -> Result<u64, String> {
            check
                .lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix(' '))
                .ok_or_else(|| format!("no {name} in {}", self.check_path().display()))?
                .trim()
                .parse::<u64>()
                .map_err(|e| format!("{name} in {}: {e}", self.check_path().display()))
        };
        let (crc, len) = (field("crc32")?, field("bytes")?);
        let (cut, scene_cut) = (field("cut")? as usize, field("scene_cut")? as usize);
        let path = self.state_path();
        let bytes = std::fs::read(&path).map_err(|e| e.to_string())?;
        if bytes.len() as u64 != len || u64::from(crc32fast::hash(&bytes)) != crc {
            return Err(format!("{} does not match its checksum", path.display()));
        }
        if cut > scene_cut {
            return Err(format!(
                "{}: cut {cut} after scene {scene_cut}",
                path.display()
            ));
        }
        Ok((path, cut, scene_cut))
    }

    /// Loads the saved state into sequence 0 of `ctx` when it passes its checks and starts with
    /// `expected[..cut]`; on any failure the sequence is left empty and the reason returned.
    pub fn load(
        &self,
        ctx: &mut LlamaContext<'_>,
        expected: &[LlamaToken],
        max_tokens: usize,
    ) -> Result<Saved, String> {
        let (path, cut, scene_cut) = self.checked()?;
        let loaded = ctx.state_seq_load_file(&path, 0, max_tokens);
        let (tokens, _) = match loaded {
            Ok(t) => t,
            Err(e) => {
                ctx.clear_kv_cache();
                return Err(format!("llama.cpp could not load {}: {e}", path.display()));
            }
        };
        if tokens.len() < scene_cut || cut > expected.len() || tokens[..cut] != expected[..cut] {
            ctx.clear_kv_cache();
            return Err(format!(
                "{} holds other tokens than the prompt's",
                path.display()
            ));
        }
        Ok(Saved {
            tokens,
            cut,
            scene_cut,
        })
    }

    /// Saves sequence 0 of `ctx` (which holds exactly `tokens`) with its cuts: written beside the
    /// old files and renamed over them, so a reader never sees half a file. Keeps the newest
    /// `KEEP` states in the folder. Returns the bytes written.
    pub fn save(
        &self,
        ctx: &LlamaContext<'_>,
        tokens: &[LlamaToken],
        cut: usize,
        scene_cut: usize,
    ) -> Result<usize, String> {
        std::fs::create_dir_all(&self.dir)
            .map_err(|e| format!("creating {}: {e}", self.dir.display()))?;
        // Temporary files under random names, each removed unless it is renamed into place.
        let temporary = || {
            tempfile::Builder::new()
                .prefix(&format!(".{}.", self.key))
                .suffix(".tmp")
                .tempfile_in(&self.dir)
                .map_err(|e| format!("creating a file in {}: {e}", self.dir.display()))
        };
        let result = (|| {
            let state = temporary()?;
            ctx.state_seq_save_file(state.path(), 0, tokens)
                .map_err(|e| format!("llama.cpp could not save the state: {e}"))?;
            let bytes = std::fs::read(state.path()).map_err(|e| e.to_string())?;
            let mut check = temporary()?;
            write!(
                check,
                "crc32 {}\nbytes {}\ncut {cut}\nscene_cut {scene_cut}\n",
                crc32fast::hash(&bytes),
                bytes.len()
            )
            .map_err(|e| e.to_string())?;
            // The checksum goes last: until it is there the state is not trusted.
            state
                .persist(self.state_path())
                .map_err(|e| e.to_string())?;
            check
                .persist(self.check_path())
                .map_err(|e| e.to_string())?;
            Ok(bytes.len())
        })();
        self.prune();
        result
    }

    /// Removes all but the `KEEP` most recently written states (and stray temporary files of
    /// processes that stopped while writing, once they are an hour old).
    fn prune(&self) {
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let mut states = Vec::new();
        for e in entries.flatten() {
            let path = e.path();
            let name = e.file_name().to_string_lossy().to_string();
            let modified = e.metadata().and_then(|m| m.modified()).ok();
            if name.ends_with(".tmp") {
                if modified.is_some_and(|t| t.elapsed().is_ok_and(|d| d.as_secs() > 3600)) {
                    let _ = std::fs::remove_file(&path);
                }
            } else if let Some(key) = name.strip_suffix(".state") {
                states.push((modified, key.to_string()));
            }
        }
        states.sort_by_key(|s| std::cmp::Reverse(s.0));
        for (_, key) in states.into_iter().skip(KEEP) {
            let _ = std::fs::remove_file(self.dir.join(format!("{key}.state")));
            let _ = std::fs::remove_file(self.dir.join(format!("{key}.check")));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_key_changes_with_any_part() {
        let dir = Path::new("/tmp");
        let a = PrefixStore::new(dir, &["model".into(), "text".into()]);
        let b = PrefixStore::new(dir, &["model".into(), "text!".into()]);
        // Parts are length-prefixed: moving a boundary is another key.
        let c = PrefixStore::new(dir, &["modelt".into(), "ext".into()]);
        assert_ne!(a.key, b.key);
        assert_ne!(a.key, c.key);
        assert_eq!(
            a.key,
            PrefixStore::new(dir, &["model".into(), "text".into()]).key
        );
    }

    #[test]
    fn a_state_whose_checksum_fails_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let store = PrefixStore::new(dir.path(), &["x".into()]);
        assert!(store.checked().is_err(), "nothing saved yet");
        std::fs::write(store.state_path(), b"0123456789").unwrap();
        let crc = crc32fast::hash(b"0123456789");
        std::fs::write(
            store.check_path(),
            format!("crc32 {crc}\nbytes 10\ncut 4\nscene_cut 6\n"),
        )
        .unwrap();
        let (_, cut, scene_cut) = store.checked().unwrap();
        assert_eq!((cut, scene_cut), (4, 6));
        // One byte changed, same length.
        std::fs::write(store.state_path(), b"0123456780").unwrap();
        let e = store.checked().unwrap_err();
        assert!(e.contains("checksum"), "{e}");
        // Truncated.
        std::fs::write(store.state_path(), b"01234").unwrap();
        assert!(store.checked().is_err());
    }

    #[test]
    fn file_identity_follows_the_contents_size() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("m.gguf");
        std::fs::write(&f, b"abc").unwrap();
        let first = file_identity(&f);
        std::fs::write(&f, b"abcd").unwrap();
        assert_ne!(first, file_identity(&f));
        assert!(file_identity(&dir.path().join("none")).ends_with("missing"));
    }
}
