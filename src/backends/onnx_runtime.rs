//! ONNX Runtime (`ort`, loaded dynamically), shared by the local models:
//! the depth model and the YOLOX detector load it the same way, check its
//! version the same way and build their sessions with the same settings.
//!
//! The library is loaded once per process, after its version was read
//! through `OrtGetApiBase()->GetVersionString()` and found to be 1.31.x:
//! `ort` rc.15 speaks API level 31, and a mismatched library can abort the
//! process instead of failing cleanly.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::session::Session;
use ort::value::ValueType;

use super::BackendError;

/// The ONNX Runtime minor version `ort` 2.0.0-rc.15 (`api-31`) is built for.
pub const REQUIRED_MINOR_VERSION: u32 = 31;

/// Where a model's graph comes from.
pub enum ModelBytes<'a> {
    File(&'a Path),
    /// A model compiled into the binary (the shipped detector).
    Embedded(&'a [u8]),
}

/// The loaded ONNX Runtime of this process.
pub struct Runtime {
    pub library: PathBuf,
    pub version: String,
    environment: ort::environment::Environment,
}

static RUNTIME: OnceLock<Runtime> = OnceLock::new();
static RUNTIME_INIT: Mutex<()> = Mutex::new(());

/// The library path from the flag, else from `ORT_DYLIB_PATH`.
pub fn library_path(flag: Option<&Path>) -> Result<PathBuf, BackendError> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => Ok(PathBuf::from(p)),
        _ => Err(BackendError::Unavailable(
            "ONNX Runtime 1.31 was not given: give its library with --ort-lib or ORT_DYLIB_PATH \
             (`tests/fetch-onnxruntime` downloads it and prints its path)"
                .into(),
        )),
    }
}

/// Accepts `1.31.x` only.
pub fn check_version(version: &str) -> Result<(), String> {
    let mut parts = version.trim().split('.');
    let major = parts.next().and_then(|p| p.parse::<u32>().ok());
    let minor = parts.next().and_then(|p| p.parse::<u32>().ok());
    if major == Some(1) && minor == Some(REQUIRED_MINOR_VERSION) {
        Ok(())
    } else {
        Err(format!(
            "is ONNX Runtime {version:?}, but this build needs 1.{REQUIRED_MINOR_VERSION}.x"
        ))
    }
}

/// Reads the version string of the ONNX Runtime library at `path` without handing it to `ort`.
pub fn library_version(path: &Path) -> Result<String, BackendError> {
    let shown = path.display();
    if !path.is_file() {
        return Err(BackendError::Unavailable(format!(
            "the ONNX Runtime library {shown} does not exist"
        )));
    }
    // SAFETY: loading a shared library runs its initialisers; this is the library the
    // operator named for ONNX Runtime, the same one `ort` loads next.
    let library = unsafe { libloading::Library::new(path) }
        .map_err(|e| BackendError::Unavailable(format!("cannot load the ONNX Runtime library {shown}: {e}")))?;
    // SAFETY: the symbol has this C signature in every ONNX Runtime release.
    let get_api_base =
        unsafe { library.get::<unsafe extern "system" fn() -> *const ort::sys::OrtApiBase>(b"OrtGetApiBase\0") }
            .map_err(|_| BackendError::Unavailable(format!("{shown} is not ONNX Runtime: it has no OrtGetApiBase")))?;
    // SAFETY: OrtGetApiBase returns a pointer to a static table, or null.
    let base = unsafe { get_api_base() };
    if base.is_null() {
        return Err(BackendError::Unavailable(format!(
            "{shown}: OrtGetApiBase returned nothing"
        )));
    }
    // SAFETY: the table is static; GetVersionString returns a static NUL-terminated string.
    let version = unsafe {
        let text = ((*base).GetVersionString)();
        if text.is_null() {
            return Err(BackendError::Unavailable(format!("{shown}: no version string")));
        }
        std::ffi::CStr::from_ptr(text).to_string_lossy().into_owned()
    };
    Ok(version)
}

/// The runtime this process loaded, if any (readiness; `None` until a local model is loaded).
pub fn loaded_runtime() -> Option<&'static Runtime> {
    RUNTIME.get()
}

/// Loads ONNX Runtime once per process; later calls get the same runtime.
pub fn runtime(flag: Option<&Path>) -> Result<&'static Runtime, BackendError> {
    let _guard = RUNTIME_INIT.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(rt) = RUNTIME.get() {
        return Ok(rt);
    }
    let library = library_path(flag)?;
    let version = library_version(&library)?;
    check_version(&version)
        .map_err(|why| BackendError::Unavailable(format!("the library {} {why}", library.display())))?;
    let environment = ort::init_from(&library)
        .map_err(|e| BackendError::Unavailable(format!("cannot load ONNX Runtime: {e}")))?
        .with_name("seesay")
        .build()
        .map_err(|e| BackendError::Unavailable(format!("cannot start ONNX Runtime: {e}")))?;
    tracing::info!(library = %library.display(), %version, "ONNX Runtime loaded");
    Ok(RUNTIME.get_or_init(|| Runtime {
        library,
        version,
        environment,
    }))
}

pub fn describe_type(dtype: &ValueType) -> String {
    match (dtype.tensor_type(), dtype.tensor_shape()) {
        (Some(t), Some(shape)) => {
            let dims: Vec<String> = shape
                .iter()
                .map(|&d| if d < 0 { "?".into() } else { d.to_string() })
                .collect();
            format!("{t:?} [{}]", dims.join(", "))
        }
        _ => format!("{dtype:?}"),
    }
}

/// A session of `model` with `threads` intra-op threads and one inter-op thread, the
/// settings of every local model: a run computes on one CPU worker, and `--workers`
/// bounds how many run at once. `what` names the model in errors ("the depth model x.onnx").
pub fn session(rt: &Runtime, model: ModelBytes<'_>, threads: usize, what: &str) -> Result<Session, BackendError> {
    let fail = |e: String| BackendError::Unavailable(format!("cannot load {what}: {e}"));
    let mut builder = Session::builder(&rt.environment)
        .map_err(|e| fail(e.to_string()))?
        .with_intra_threads(threads.max(1))
        .map_err(|e| fail(e.to_string()))?
        .with_inter_threads(1)
        .map_err(|e| fail(e.to_string()))?;
    match model {
        ModelBytes::File(path) => builder.commit_from_file(path),
        ModelBytes::Embedded(bytes) => builder.commit_from_memory(bytes),
    }
    .map_err(|e| fail(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_1_31_is_accepted() {
        assert!(check_version("1.31.1").is_ok());
        assert!(check_version("1.31.0").is_ok());
        let err = check_version("1.20.2").unwrap_err();
        assert!(err.contains("1.20.2") && err.contains("1.31.x"), "{err}");
        assert!(check_version("2.31.0").is_err());
        assert!(check_version("garbage").is_err());
    }

    #[test]
    fn a_missing_library_is_a_clear_error() {
        let err = library_version(Path::new("/nonexistent/libonnxruntime.so.1.31.1")).unwrap_err();
        assert!(err.to_string().contains("does not exist"), "{err}");
    }
}
