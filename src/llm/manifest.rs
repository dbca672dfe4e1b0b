//! `models/manifest.toml`: the models inteliplan knows by name, with size and sha256.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{LlmError, PromptFormat};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelEntry {
    pub name: String,
    pub file: String,
    pub size_bytes: u64,
    pub sha256: String,
    pub prompt_format: PromptFormat,
    #[serde(default)]
    pub licence: String,
    #[serde(default)]
    pub pypi_chunks: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub default: String,
    pub models: Vec<ModelEntry>,
    #[serde(skip)]
    pub dir: PathBuf,
}

impl Manifest {
    pub fn load(dir: &Path) -> Result<Manifest, LlmError> {
        let path = dir.join("manifest.toml");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            LlmError::ModelFile(format!(
                "cannot read model manifest {}: {e}",
                path.display()
            ))
        })?;
        let mut m: Manifest = toml::from_str(&text).map_err(|e| {
            let line = e
                .span()
                .map(|s| crate::world::line_of(&text, s.start))
                .unwrap_or(0);
            LlmError::ModelFile(format!(
                "{} in model manifest {}:{line}",
                e.message(),
                path.display()
            ))
        })?;
        if !m.models.iter().any(|e| e.name == m.default) {
            return Err(LlmError::ModelFile(format!(
                "default model \"{}\" is not listed in {}",
                m.default,
                path.display()
            )));
        }
        m.dir = dir.to_path_buf();
        Ok(m)
    }

    pub fn default_entry(&self) -> &ModelEntry {
        self.models
            .iter()
            .find(|e| e.name == self.default)
            .unwrap_or(&self.models[0])
    }

    pub fn path_of(&self, entry: &ModelEntry) -> PathBuf {
        self.dir.join(&entry.file)
    }

    /// The entry whose file name matches `path`, if any.
    pub fn entry_for(&self, path: &Path) -> Option<&ModelEntry> {
        let name = path.file_name()?.to_str()?;
        self.models.iter().find(|e| e.file == name)
    }
}
