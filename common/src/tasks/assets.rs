//! Where the Gymnasium model files are: `$AWET_ASSETS` at run time, else the `third_party/assets`
//! folder that `deploy/setup.sh` fills (its path is baked in at build time by
//! `.cargo/config.toml`).

use std::path::PathBuf;

/// The model files are missing.
#[derive(Debug, Clone, thiserror::Error)]
#[error(
    "MuJoCo model file {path} not found; run `deploy/setup.sh` (it fetches MuJoCo 3.17.0 and the \
     Gymnasium model files), or point AWET_ASSETS at a folder that has them"
)]
pub struct AssetsError {
    pub path: PathBuf,
}

/// The folder holding `gymnasium/` and `fetch/` model files.
pub fn assets_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("AWET_ASSETS") {
        return PathBuf::from(dir);
    }
    match option_env!("AWET_ASSETS_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from("third_party/assets"),
    }
}

/// The path of one model file under [`assets_dir`], checked to exist.
pub(crate) fn model_path(relative: &str) -> Result<PathBuf, AssetsError> {
    let path = assets_dir().join(relative);
    if path.is_file() { Ok(path) } else { Err(AssetsError { path }) }
}
