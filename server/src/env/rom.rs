//! Finding and checking the Pong ROM. No ROM is shipped: `scripts/setup` copies it
//! from the `ale-py` wheel on PyPI. Everything is checked here, before ALE sees the
//! file, because ALE aborts the process on a bad ROM.

use super::ale::Spares;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// md5 of the Pong ROM that ale-py ships (`ale_py/roms/pong.bin`).
pub const PONG_MD5: &str = "60e0ea3cbe0913d39803477945e9e5ec";

/// Environment variable that overrides the ROM location.
pub const ROM_ENV: &str = "GATS_ROM";

/// Where the ROM is looked for when neither a path nor `GATS_ROM` is given, relative
/// to the current directory and then to the workspace this binary was built in.
pub const DEFAULT_ROM: &str = "roms/pong.bin";

const FIX: &str = "run `scripts/setup` (it copies the ROM from the ale-py wheel), \
     or pass --rom / set GATS_ROM to a copy of ale_py/roms/pong.bin";

/// Why the ROM cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RomError {
    /// No file at any searched place.
    #[error("Pong ROM not found (looked in {searched}); {FIX}")]
    NotFound {
        /// The places looked in.
        searched: String,
    },
    /// The file exists but is not the expected ROM.
    #[error("{path} is not the Pong ROM (md5 {found}, expected {PONG_MD5}); {FIX}")]
    WrongMd5 {
        /// The file.
        path: PathBuf,
        /// Its md5.
        found: String,
    },
    /// The file could not be read.
    #[error("cannot read ROM {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// A checked Pong ROM on disk, in a file named `pong.bin` as ALE requires (ALE picks
/// the game's settings by file name).
///
/// A ROM may carry [`Spares`] ([`Rom::with_spares`]): emulators of every env made on it are
/// then taken from loaded ones kept ready and given back when the env goes.
#[derive(Debug, Clone)]
pub struct Rom {
    path: PathBuf,
    spares: Option<Arc<Spares>>,
}

impl PartialEq for Rom {
    fn eq(&self, other: &Rom) -> bool {
        self.path == other.path
    }
}

impl Eq for Rom {}

impl Rom {
    /// Finds the ROM: `explicit`, else `$GATS_ROM`, else [`DEFAULT_ROM`] under the
    /// current directory or the workspace root; checks its md5.
    pub fn locate(explicit: Option<&Path>) -> Result<Rom, RomError> {
        let candidates: Vec<PathBuf> = match explicit {
            Some(p) => vec![p.to_path_buf()],
            None => match std::env::var_os(ROM_ENV) {
                Some(p) => vec![PathBuf::from(p)],
                None => vec![
                    PathBuf::from(DEFAULT_ROM),
                    Path::new(env!("CARGO_MANIFEST_DIR"))
                        .join("..")
                        .join(DEFAULT_ROM),
                ],
            },
        };
        let found = candidates
            .iter()
            .find(|p| p.is_file())
            .ok_or_else(|| RomError::NotFound {
                searched: candidates
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
            })?;
        Rom::check(found)
    }

    /// Checks that `path` holds the Pong ROM. A correct ROM under another file name is
    /// copied to a `pong.bin` in a fresh directory of the temp directory (ALE goes by the
    /// name): a random name, created exclusively and private to this user, so that no one
    /// can plant a file or a link there first.
    pub fn check(path: &Path) -> Result<Rom, RomError> {
        let io = |source| RomError::Io {
            path: path.to_path_buf(),
            source,
        };
        let bytes = std::fs::read(path).map_err(io)?;
        let found = format!("{:x}", md5::compute(&bytes));
        if found != PONG_MD5 {
            return Err(RomError::WrongMd5 {
                path: path.to_path_buf(),
                found,
            });
        }
        if path.file_name().and_then(|n| n.to_str()) == Some("pong.bin") {
            return Ok(Rom {
                path: path.to_path_buf(),
                spares: None,
            });
        }
        let dir = private_dir().map_err(io)?;
        let renamed = dir.join("pong.bin");
        use std::io::Write;
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&renamed)
            .and_then(|mut f| f.write_all(&bytes))
            .map_err(io)?;
        Ok(Rom {
            path: renamed,
            spares: None,
        })
    }

    /// The file ALE loads.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// This ROM with `keep` loaded emulators kept ready by a background thread (it loads
    /// one whenever one is taken) and emulators of dropped envs kept for reuse: an env
    /// made on it costs a state restore, microseconds, instead of a ROM load (about
    /// 0.1 s, one at a time under ALE's global lock) while spares last.
    pub fn with_spares(mut self, keep: usize) -> Rom {
        let spares = Spares::new(keep);
        spares.fill_in_background(self.clone());
        self.spares = Some(spares);
        self
    }

    /// The spares envs on this ROM draw from, if any.
    pub fn spares(&self) -> Option<&Arc<Spares>> {
        self.spares.as_ref()
    }

    /// This ROM handing out emulators from `spares` (filled by whoever made them).
    pub fn sharing(mut self, spares: Arc<Spares>) -> Rom {
        self.spares = Some(spares);
        self
    }
}

/// A new directory `gats-rom-<random>` in the temp directory, mode 0700 on Unix.
fn private_dir() -> std::io::Result<PathBuf> {
    let mut rng = rand::thread_rng();
    loop {
        let name = format!("gats-rom-{:016x}", rand::Rng::gen::<u64>(&mut rng));
        let dir = std::env::temp_dir().join(name);
        let mut builder = std::fs::DirBuilder::new();
        #[cfg(unix)]
        std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
        match builder.create(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_renamed_rom_is_copied_to_a_fresh_private_directory_each_time() {
        let Ok(rom) = Rom::locate(None) else {
            return; // no ROM here: the other tests say so
        };
        let bytes = std::fs::read(rom.path()).unwrap();
        let dir = std::env::temp_dir().join(format!("gats-rom-rename-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let other = dir.join("PONG.BIN");
        std::fs::write(&other, &bytes).unwrap();
        let (a, b) = (Rom::check(&other).unwrap(), Rom::check(&other).unwrap());
        // A path fixed by the process id was predictable and shared by both calls.
        assert_ne!(a.path(), b.path());
        for r in [&a, &b] {
            assert_eq!(r.path().file_name().unwrap(), "pong.bin");
            assert_eq!(std::fs::read(r.path()).unwrap(), bytes);
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let mode = std::fs::metadata(r.path().parent().unwrap())
                    .unwrap()
                    .permissions()
                    .mode();
                assert_eq!(mode & 0o077, 0, "the directory is private");
            }
            std::fs::remove_dir_all(r.path().parent().unwrap()).unwrap();
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_rom_names_the_fix() {
        let err = Rom::locate(Some(Path::new("/nonexistent/pong.bin")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("scripts/setup"), "{err}");
        assert!(err.contains("/nonexistent/pong.bin"), "{err}");
    }

    #[test]
    fn wrong_rom_is_refused_before_ale_sees_it() {
        let dir = std::env::temp_dir().join(format!("gats-rom-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let fake = dir.join("pong.bin");
        std::fs::write(&fake, b"not a rom").unwrap();
        let err = Rom::locate(Some(&fake)).unwrap_err();
        assert!(matches!(err, RomError::WrongMd5 { .. }), "{err}");
        assert!(err.to_string().contains(PONG_MD5));
    }
}
