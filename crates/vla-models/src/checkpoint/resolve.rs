//! Where a checkpoint lives: a local directory, or `hf://org/repo[@revision]` resolved through the
//! Hugging Face hub cache (the layout `huggingface_hub` and `hf-hub` share:
//! `<cache>/models--org--repo/{refs/<revision>, snapshots/<commit>/...}`).

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The scheme of hub checkpoint specs.
const HF_SCHEME: &str = "hf://";

/// A parsed `hf://org/repo[@revision]` spec.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HfSpec {
    /// `org/repo`.
    pub repo_id: String,
    /// A branch, tag or commit hash; `main` when the spec names none.
    pub revision: String,
}

impl std::fmt::Display for HfSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{HF_SCHEME}{}@{}", self.repo_id, self.revision)
    }
}

/// How `hf://` specs are resolved. [`HubOptions::from_env`] reads the usual variables; tests and
/// embedders can build one explicitly.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HubOptions {
    /// The hub cache directory (the one holding `models--*` folders).
    pub cache_dir: PathBuf,
    /// Never try the network.
    pub offline: bool,
    /// Hub endpoint; `None` = `https://huggingface.co`.
    pub endpoint: Option<String>,
    /// Access token; `None` = the token file next to the cache, if any.
    pub token: Option<String>,
}

impl HubOptions {
    /// From the environment, with `huggingface_hub`'s precedence:
    /// cache = `HF_HUB_CACHE`, else `HF_HOME/hub`, else `XDG_CACHE_HOME/huggingface/hub`,
    /// else `~/.cache/huggingface/hub`; offline when `HF_HUB_OFFLINE` is 1/true/yes/on;
    /// `HF_ENDPOINT`; `HF_TOKEN`.
    pub fn from_env() -> Result<Self> {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.trim().is_empty());
        let cache_dir = if let Some(dir) = var("HF_HUB_CACHE") {
            PathBuf::from(dir)
        } else if let Some(home) = var("HF_HOME") {
            PathBuf::from(home).join("hub")
        } else if let Some(xdg) = var("XDG_CACHE_HOME") {
            PathBuf::from(xdg).join("huggingface").join("hub")
        } else if let Some(home) = var("HOME").or_else(|| var("USERPROFILE")) {
            PathBuf::from(home).join(".cache").join("huggingface").join("hub")
        } else {
            return Err(Error::Config("cannot locate the Hugging Face cache: set HF_HUB_CACHE or HF_HOME".into()));
        };
        let offline = var("HF_HUB_OFFLINE").is_some_and(|v| matches!(v.trim().to_ascii_lowercase().as_str(), "1" | "true" | "yes" | "on"));
        Ok(Self { cache_dir, offline, endpoint: var("HF_ENDPOINT"), token: var("HF_TOKEN") })
    }
}

/// Parse `hf://org/repo[@revision]`.
pub fn parse_hf_spec(spec: &str) -> Result<HfSpec> {
    let bad = |why: &str| Error::Config(format!("checkpoint `{spec}`: {why}"));
    let rest = spec.strip_prefix(HF_SCHEME).ok_or_else(|| bad("not an hf:// spec"))?;
    let (repo_id, revision) = match rest.split_once('@') {
        Some((repo, rev)) => (repo, rev),
        None => (rest, "main"),
    };
    let parts: Vec<&str> = repo_id.split('/').collect();
    if parts.len() != 2 || parts.iter().any(|p| p.is_empty()) {
        return Err(bad("expected hf://org/repo[@revision]"));
    }
    if revision.is_empty() {
        return Err(bad("empty revision after `@`"));
    }
    Ok(HfSpec { repo_id: repo_id.to_string(), revision: revision.to_string() })
}

/// `<cache>/models--org--repo`.
pub fn cache_repo_dir(cache_dir: &Path, repo_id: &str) -> PathBuf {
    cache_dir.join(format!("models--{}", repo_id.replace('/', "--")))
}

/// Resolve a checkpoint spec to a local directory, with [`HubOptions::from_env`] for `hf://`.
///
/// A local path must be an existing directory. `hf://org/repo[@revision]` uses the cached
/// snapshot when there is one (`refs/<revision>` → `snapshots/<commit>`, or `snapshots/<revision>`
/// for a commit hash) and otherwise downloads the repository into the cache, unless offline.
pub fn resolve(spec: &str) -> Result<PathBuf> {
    if spec.starts_with(HF_SCHEME) {
        resolve_with(spec, &HubOptions::from_env()?)
    } else {
        resolve_local(spec)
    }
}

/// [`resolve`] with explicit hub options.
pub fn resolve_with(spec: &str, opts: &HubOptions) -> Result<PathBuf> {
    if !spec.starts_with(HF_SCHEME) {
        return resolve_local(spec);
    }
    let hf = parse_hf_spec(spec)?;
    let repo_dir = cache_repo_dir(&opts.cache_dir, &hf.repo_id);
    if let Some(dir) = cached_snapshot(&repo_dir, &hf.revision) {
        tracing::debug!(spec, dir = %dir.display(), "checkpoint found in the hub cache");
        return Ok(dir);
    }
    if opts.offline {
        return Err(Error::Checkpoint {
            path: repo_dir,
            message: format!(
                "{hf} is not in the local Hugging Face cache ({}) and HF_HUB_OFFLINE is set, \
                 so it cannot be fetched",
                opts.cache_dir.display()
            ),
        });
    }
    tracing::info!(%hf, cache = %opts.cache_dir.display(), "downloading checkpoint");
    download(&hf, opts).map_err(|why| Error::Checkpoint {
        path: repo_dir,
        message: format!("{hf} is not in the local Hugging Face cache ({}) and cannot be fetched: {why}", opts.cache_dir.display()),
    })
}

fn resolve_local(spec: &str) -> Result<PathBuf> {
    let path = PathBuf::from(spec);
    match std::fs::metadata(&path) {
        Ok(m) if m.is_dir() => Ok(path),
        Ok(_) => Err(Error::Checkpoint { path, message: "is not a directory (a checkpoint is a directory or hf://org/repo)".into() }),
        Err(source) => Err(Error::Io { path, source }),
    }
}

/// The snapshot directory of `revision` in a repo's cache folder, if present.
fn cached_snapshot(repo_dir: &Path, revision: &str) -> Option<PathBuf> {
    let snapshots = repo_dir.join("snapshots");
    if let Ok(commit) = std::fs::read_to_string(repo_dir.join("refs").join(revision)) {
        let dir = snapshots.join(commit.trim());
        if dir.is_dir() {
            return Some(dir);
        }
    }
    // A commit hash names its snapshot directly (no ref file).
    let dir = snapshots.join(revision);
    if !revision.contains('/') && dir.is_dir() {
        return Some(dir);
    }
    None
}

/// Download every file of the repository at `revision` into the cache; the snapshot directory.
fn download(hf: &HfSpec, opts: &HubOptions) -> std::result::Result<PathBuf, String> {
    use hf_hub::api::sync::ApiBuilder;
    use hf_hub::{Cache, Repo, RepoType};

    let mut builder = ApiBuilder::from_cache(Cache::new(opts.cache_dir.clone()))
        // hf-hub's per-file progress bars on a terminal; log lines otherwise.
        .with_progress(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_retries(1);
    if let Some(endpoint) = &opts.endpoint {
        builder = builder.with_endpoint(endpoint.clone());
    }
    if opts.token.is_some() {
        builder = builder.with_token(opts.token.clone());
    }
    let api = builder.build().map_err(|e| e.to_string())?;
    let repo = api.repo(Repo::with_revision(hf.repo_id.clone(), RepoType::Model, hf.revision.clone()));
    let info = repo.info().map_err(|e| format!("listing the repository: {e}"))?;
    for sibling in &info.siblings {
        tracing::info!(file = %sibling.rfilename, %hf, "fetching");
        repo.get(&sibling.rfilename).map_err(|e| format!("downloading `{}`: {e}", sibling.rfilename))?;
    }
    let repo_dir = cache_repo_dir(&opts.cache_dir, &hf.repo_id);
    cached_snapshot(&repo_dir, &hf.revision)
        .or_else(|| cached_snapshot(&repo_dir, &info.sha))
        .ok_or_else(|| format!("downloaded, but no snapshot for commit {} in the cache", info.sha))
}
