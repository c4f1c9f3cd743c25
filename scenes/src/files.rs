//! Writing the project's text files (configs, run ids, summaries, CSVs): one error type that
//! says which file and what was being done, for every crate that writes one.

use std::path::{Path, PathBuf};

/// An I/O failure on `path` while doing `what` ("read", "write", "create"…).
#[derive(Debug, thiserror::Error)]
#[error("cannot {what} {}", path.display())]
pub struct FileError {
    pub what: &'static str,
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

impl FileError {
    /// The error of an I/O call on `path`, for `map_err`.
    pub fn on(what: &'static str, path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| FileError { what, path, source }
    }
}

/// Writes `text` to `path`, creating its folder first, through a temporary file beside it
/// and a rename: a process stopped while writing leaves the old file or the new one, never
/// a part (a run's state must survive a kill).
pub fn write_file(path: &Path, text: &str) -> Result<(), FileError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(FileError::on("create", dir))?;
    }
    let mut partial = path.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    std::fs::write(&partial, text).map_err(FileError::on("write", &partial))?;
    std::fs::rename(&partial, path).map_err(FileError::on("write", path))
}

/// Appends `text` to `path`, creating the file if it does not exist.
pub fn append_file(path: &Path, text: &str) -> Result<(), FileError> {
    use std::io::Write;
    std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(path)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .map_err(FileError::on("append to", path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_are_written_into_new_folders_appended_and_failures_name_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("a/b/run.csv");
        write_file(&path, "x\n").unwrap();
        append_file(&path, "y\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "x\ny\n");
        // A rewrite replaces the whole file and leaves no temporary file behind.
        write_file(&path, "z\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "z\n");
        let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["run.csv"]);
        // A file where a folder must be.
        let e = write_file(&path.join("under-a-file.txt"), "z").unwrap_err();
        assert_eq!(e.what, "create");
        assert!(e.to_string().contains("run.csv"), "{e}");
    }
}
