//! Reading the line-oriented files of a run directory (`events.jsonl`, `trajectory.csv`) the same
//! way everywhere: whole lines only (a run killed mid-write may end in half a line, which is left
//! out), and any other line that does not parse is an error naming the file and the line, never
//! dropped silently.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A run-directory file that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RunFileError {
    /// The file could not be read.
    #[error("reading {}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A whole line of the file is not in its format.
    #[error("{}: line {line}: {message}", path.display())]
    Line {
        /// The file.
        path: PathBuf,
        /// The line, from 1 (for a CSV file, the header is line 1).
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// The file's bytes up to its last newline (a torn last line is left out).
fn whole_lines(path: &Path) -> Result<Vec<u8>, RunFileError> {
    let mut bytes = std::fs::read(path).map_err(|source| RunFileError::Read {
        path: path.to_owned(),
        source,
    })?;
    if !bytes.ends_with(b"\n") {
        let whole = bytes.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
        bytes.truncate(whole);
    }
    Ok(bytes)
}

/// Every whole line of a JSON-lines file (`events.jsonl`), parsed as `T`; blank lines skipped.
pub fn read_json_lines<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, RunFileError> {
    let bytes = whole_lines(path)?;
    let text = String::from_utf8_lossy(&bytes);
    let mut out = Vec::new();
    for (index, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let value = serde_json::from_str(line).map_err(|e| RunFileError::Line {
            path: path.to_owned(),
            line: index + 1,
            message: e.to_string(),
        })?;
        out.push(value);
    }
    Ok(out)
}

/// Every whole row of a CSV file with a header (`trajectory.csv`), parsed as `T`.
pub fn read_csv_rows<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, RunFileError> {
    let bytes = whole_lines(path)?;
    let mut reader = csv::Reader::from_reader(bytes.as_slice());
    let mut out = Vec::new();
    for (index, row) in reader.deserialize::<T>().enumerate() {
        let row = row.map_err(|e| RunFileError::Line {
            path: path.to_owned(),
            line: index + 2,
            message: e.to_string(),
        })?;
        out.push(row);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize, PartialEq)]
    struct Row {
        t: f64,
        x: f64,
    }

    #[test]
    fn a_torn_last_line_is_left_out_and_any_other_bad_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let events = dir.path().join("events.jsonl");
        std::fs::write(&events, "{\"a\": 1}\n\n{\"a\": 2}\n{\"a\": 3, \"to").unwrap();
        let values: Vec<serde_json::Value> = read_json_lines(&events).unwrap();
        assert_eq!(values.len(), 2);
        std::fs::write(&events, "{\"a\": 1}\nnot json\n{\"a\": 2}\n").unwrap();
        let err = read_json_lines::<serde_json::Value>(&events)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("events.jsonl: line 2:"),
            "names the file and the line: {err}"
        );
        let csv = dir.path().join("trajectory.csv");
        std::fs::write(&csv, "t,x\n0.0,1.0\n0.001,2.0\n0.002,3").unwrap();
        let rows: Vec<Row> = read_csv_rows(&csv).unwrap();
        assert_eq!(rows, [Row { t: 0.0, x: 1.0 }, Row { t: 0.001, x: 2.0 }]);
        std::fs::write(&csv, "t,x\n0.0,1.0\n0.001,oops\n0.002,3.0\n").unwrap();
        let err = read_csv_rows::<Row>(&csv).unwrap_err().to_string();
        assert!(err.contains("trajectory.csv: line 3:"), "{err}");
        let missing = read_json_lines::<serde_json::Value>(&dir.path().join("nope.jsonl"));
        assert!(matches!(missing, Err(RunFileError::Read { .. })));
    }
}
