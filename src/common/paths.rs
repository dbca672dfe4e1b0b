//! The user's folders for what inteliplan keeps between runs: the cache (reachability graphs,
//! evaluated prompts) and the state (sessions, line history), where the XDG base directory
//! specification puts them (`$XDG_CACHE_HOME`, else `~/.cache`; `$XDG_STATE_HOME`, else
//! `~/.local/state`; read by the `dirs` crate), each overridable by a variable of its own.

use std::path::PathBuf;

/// Which of the user's folders.
#[derive(Debug, Clone, Copy)]
pub enum Kind {
    Cache,
    State,
}

/// `$var` when set, else `sub` (e.g. `inteliplan/sessions`) in the user's folder of `kind`;
/// `None` where there is no such folder (no home).
pub fn user_path(var: &str, kind: Kind, sub: &str) -> Option<PathBuf> {
    if let Some(d) = std::env::var_os(var) {
        return Some(PathBuf::from(d));
    }
    let base = match kind {
        Kind::Cache => dirs::cache_dir(),
        Kind::State => dirs::state_dir(),
    };
    base.map(|b| b.join(sub))
}
