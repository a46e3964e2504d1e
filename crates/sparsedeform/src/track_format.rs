//! The project's control-point track: its validation and its CSV form, parsed from bytes.
//!
//! One definition for both front ends (`python/sparsedeform/formats.py` and the viewer's
//! `track.rs`), so a file one accepts the other accepts. The CSV form is
//!
//! ```text
//! # fps=30.0 points=20 frames=120
//! # labels=["thumb", ...]            (optional, a JSON list of #K strings)
//! frame,point,x,y,z                  (extra columns are allowed and ignored)
//! 0,0,0.1,0.2,0.3                    one row per visible point per frame
//! ```
//! The `.npz` form (arrays `tracks` F × K × 3, `visible` F × K, `fps`, optional `labels`) is
//! unpacked by the front ends (numpy, the zip crate) and checked by [`Track::validate`].
//!
//! Hostile input: the header's `frames × points` is a claim, so it is checked against what
//! the file can hold before anything of that size is allocated ([`MAX_CLAIM_PER_ROW`]).

use crate::{Error, Result, Vec3};

/// A CSV header may claim at most this many (frame, point) slots per data row the file
/// holds, or [`MIN_CLAIM`] in all, whichever is larger: rows of invisible points are left
/// out, but a file whose header claims millions of frames for a handful of rows is refused
/// before gigabytes are allocated for it.
pub const MAX_CLAIM_PER_ROW: usize = 16;
/// The (frame, point) slots any CSV header may claim, however few rows follow (2^20, 25 MB).
pub const MIN_CLAIM: usize = 1 << 20;

/// #F frames of #K control-point positions.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Frames, #F ≥ 1.
    pub n_frames: usize,
    /// Points per frame, #K ≥ 1.
    pub n_points: usize,
    /// F·K positions, frame-major; finite where visible, anything (NaN) elsewhere.
    pub positions: Vec<Vec3>,
    /// F·K visibility, frame-major.
    pub visible: Vec<bool>,
    /// Frames per second, finite and > 0.
    pub fps: f64,
    /// #K point names, if the file has them.
    pub labels: Option<Vec<String>>,
}

impl Track {
    /// Errors unless the shapes agree, fps is finite and positive, every visible point is
    /// finite and the labels (if any) name every point once.
    pub fn validate(&self) -> Result<()> {
        let (f, k) = (self.n_frames, self.n_points);
        if f == 0 || k == 0 {
            return Err(Error::InvalidInput(format!("the track holds no frames or no points ({f} frames, {k} points)")));
        }
        let n = f.checked_mul(k).ok_or_else(|| Error::InvalidInput(format!("{f} frames of {k} points is an impossible size")))?;
        if self.positions.len() != n || self.visible.len() != n {
            return Err(Error::InvalidInput(format!(
                "{} positions and {} visibility flags for {f} frames × {k} points",
                self.positions.len(),
                self.visible.len()
            )));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(Error::InvalidInput(format!("fps must be a finite number > 0, got {:?}", self.fps)));
        }
        if let Some(i) = (0..n).find(|&i| self.visible[i] && !self.positions[i].iter().all(|x| x.is_finite())) {
            return Err(Error::InvalidInput(format!(
                "frame {} point {} is visible but its position {:?} is not finite",
                i / k,
                i % k,
                self.positions[i]
            )));
        }
        if let Some(labels) = &self.labels {
            check_labels(labels, k)?;
        }
        Ok(())
    }

    /// The position of point `point` in frame `frame`.
    pub fn position(&self, frame: usize, point: usize) -> Vec3 {
        self.positions[frame * self.n_points + point]
    }

    /// Parses and validates the CSV form (UTF-8, a leading byte-order mark allowed).
    ///
    /// Malformed text (no header, a bad number, a missing column) is [`Error::Format`];
    /// well-formed but invalid content (an index out of range, a repeated row, a bad fps,
    /// a claim the file cannot back) is [`Error::InvalidInput`]. Messages start with the
    /// line they name (`line 4: ...`); callers prefix the file.
    pub fn from_csv(bytes: &[u8]) -> Result<Track> {
        let bytes = bytes.strip_prefix(b"\xef\xbb\xbf".as_slice()).unwrap_or(bytes);
        let text = std::str::from_utf8(bytes).map_err(|e| Error::Format(format!("not UTF-8 text ({e})")))?;
        let mut meta: Vec<(&str, usize, &str)> = Vec::new(); // (key, line, value)
        let mut header: Option<(usize, [usize; 5], usize)> = None; // (line, columns, count)
        let mut rows: Vec<(usize, &str)> = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let (n, t) = (i + 1, line.trim());
            if t.is_empty() {
                continue;
            }
            if let Some(c) = t.strip_prefix('#') {
                comment(n, c.trim(), &mut meta)?;
            } else if header.is_none() {
                header = Some(header_columns(n, t)?);
            } else {
                rows.push((n, t));
            }
        }
        let get = |key: &str| {
            meta.iter().find(|m| m.0 == key).map(|m| (m.1, m.2)).ok_or_else(|| Error::Format(format!("no '# fps=... points=... frames=...' comment line ({key} missing)")))
        };
        let (fps_line, fps) = get("fps")?;
        let fps: f64 = number(fps_line, fps, "fps")?;
        let (points_line, points) = get("points")?;
        let k = integer(points_line, points, "points")?;
        let f = integer(get("frames")?.0, get("frames")?.1, "frames")?;
        if k < 1 || f < 1 {
            return Err(Error::InvalidInput(format!("line {points_line}: points and frames must be at least 1")));
        }
        let too_large = |x: i128, what: &str| usize::try_from(x).map_err(|_| Error::InvalidInput(format!("line {points_line}: {what} {x} is too large")));
        let (k, f) = (too_large(k, "points")?, too_large(f, "frames")?);
        let (_, idx, n_columns) = header.ok_or_else(|| Error::Format("no header line 'frame,point,x,y,z'".into()))?;
        let claim = f.checked_mul(k).filter(|&c| c <= MIN_CLAIM.max(rows.len().saturating_mul(MAX_CLAIM_PER_ROW)));
        let Some(slots) = claim else {
            return Err(Error::InvalidInput(format!(
                "line {points_line}: the header claims {f} frames × {k} points, but the file has only {} rows \
                 (at most {MAX_CLAIM_PER_ROW} slots per row, or {MIN_CLAIM} in all, are accepted)",
                rows.len()
            )));
        };
        let labels = match meta.iter().find(|m| m.0 == "labels") {
            None => None,
            Some(&(_, line, value)) => {
                let labels = parse_labels(value).map_err(|e| Error::Format(format!("line {line}: labels are not a JSON list of strings ({e})")))?;
                check_labels(&labels, k).map_err(|e| Error::InvalidInput(format!("line {line}: {e}")))?;
                Some(labels)
            }
        };
        let mut positions = vec![[f64::NAN; 3]; slots];
        let mut row_line = vec![0usize; slots];
        for (line, row) in rows {
            let fields = split_fields(line, row)?;
            let fields: Vec<&str> = fields.iter().map(|f| f.as_str()).collect();
            if fields.len() != n_columns {
                return Err(Error::Format(format!("line {line}: expected {n_columns} fields like the header, got {}", fields.len())));
            }
            let frame = integer(line, fields[idx[0]], "frame")?;
            let point = integer(line, fields[idx[1]], "point")?;
            let xyz = [number(line, fields[idx[2]], "x")?, number(line, fields[idx[3]], "y")?, number(line, fields[idx[4]], "z")?];
            let (frame, point) = (index(line, frame, f, "frame")?, index(line, point, k, "point")?);
            if !xyz.iter().all(|x| x.is_finite()) {
                return Err(Error::InvalidInput(format!(
                    "line {line}: frame {frame} point {point} has non-finite coordinates {xyz:?} (leave out the row of an invisible point)"
                )));
            }
            let s = frame * k + point;
            if row_line[s] != 0 {
                return Err(Error::InvalidInput(format!("line {line}: frame {frame} point {point} was already given on line {}", row_line[s])));
            }
            row_line[s] = line;
            positions[s] = xyz;
        }
        let track = Track { n_frames: f, n_points: k, positions, visible: row_line.iter().map(|&l| l > 0).collect(), fps, labels };
        track.validate()?;
        Ok(track)
    }
}

/// The comma-separated fields of one line, trimmed; a field may be quoted (`"a,b"`, with
/// `""` for a quote inside), as Python's `csv` module writes it.
fn split_fields(line: usize, text: &str) -> Result<Vec<String>> {
    let mut fields = Vec::new();
    let mut chars = text.chars().peekable();
    loop {
        let mut field = String::new();
        while chars.peek().is_some_and(|c| *c == ' ' || *c == '\t') {
            chars.next();
        }
        if chars.peek() == Some(&'"') {
            chars.next();
            loop {
                match chars.next() {
                    None => return Err(Error::Format(format!("line {line}: a quoted field is not closed"))),
                    Some('"') if chars.peek() == Some(&'"') => {
                        chars.next();
                        field.push('"');
                    }
                    Some('"') => break,
                    Some(c) => field.push(c),
                }
            }
            while chars.peek().is_some_and(|c| *c != ',') {
                field.push(chars.next().expect("peeked"));
            }
        } else {
            while chars.peek().is_some_and(|c| *c != ',') {
                field.push(chars.next().expect("peeked"));
            }
        }
        fields.push(field.trim().to_string());
        if chars.next().is_none() {
            return Ok(fields);
        }
    }
}

/// Errors unless there are `k` labels.
fn check_labels(labels: &[String], k: usize) -> Result<()> {
    if labels.len() != k {
        return Err(Error::InvalidInput(format!("{} labels for {k} points", labels.len())));
    }
    Ok(())
}

/// Collects `fps=`/`points=`/`frames=` and `labels=` comments; others are ignored.
fn comment<'a>(line: usize, c: &'a str, meta: &mut Vec<(&'a str, usize, &'a str)>) -> Result<()> {
    let pairs: Vec<(&str, &str)> = if let Some(v) = c.strip_prefix("labels=") {
        vec![("labels", v)]
    } else if c.starts_with("fps=") {
        c.split_whitespace().map(|w| w.split_once('=').unwrap_or((w, ""))).collect()
    } else {
        return Ok(());
    };
    for (key, value) in pairs {
        if let Some(first) = meta.iter().find(|m| m.0 == key) {
            return Err(Error::Format(format!("line {line}: {key} is given again (first on line {})", first.1)));
        }
        meta.push((key, line, value));
    }
    Ok(())
}

/// The positions of `frame,point,x,y,z` in the header and its column count.
fn header_columns(line: usize, t: &str) -> Result<(usize, [usize; 5], usize)> {
    let names = split_fields(line, t)?;
    let names: Vec<&str> = names.iter().map(|f| f.as_str()).collect();
    for (i, n) in names.iter().enumerate() {
        if names[..i].contains(n) {
            return Err(Error::Format(format!("line {line}: column '{n}' appears twice")));
        }
    }
    let want = ["frame", "point", "x", "y", "z"];
    let missing: Vec<&str> = want.iter().copied().filter(|w| !names.contains(w)).collect();
    if !missing.is_empty() {
        return Err(Error::Format(format!("line {line}: header '{t}' lacks column(s) {} (expected frame,point,x,y,z)", missing.join(", "))));
    }
    let pos = want.map(|w| names.iter().position(|n| *n == w).expect("checked above"));
    Ok((line, pos, names.len()))
}

/// A decimal integer, optionally signed (no point or exponent: `7.5` and `1e3` are refused).
fn integer(line: usize, token: &str, what: &str) -> Result<i128> {
    let digits = token.strip_prefix(['+', '-']).unwrap_or(token);
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return Err(Error::Format(format!("line {line}: {what} '{token}' is not an integer")));
    }
    token.parse::<i128>().map_err(|_| Error::InvalidInput(format!("line {line}: {what} {token} is too large")))
}

/// `x` as an index below `len`, else an out-of-range error.
fn index(line: usize, x: i128, len: usize, what: &str) -> Result<usize> {
    usize::try_from(x).ok().filter(|&i| i < len).ok_or_else(|| Error::InvalidInput(format!("line {line}: {what} {x} out of range (valid 0..{})", len - 1)))
}

/// A decimal number (`inf` and `nan` parse; the callers decide whether they are allowed).
fn number(line: usize, token: &str, what: &str) -> Result<f64> {
    token.parse::<f64>().map_err(|_| Error::Format(format!("line {line}: {what} '{token}' is not a number")))
}

/// A JSON list of strings.
fn parse_labels(value: &str) -> std::result::Result<Vec<String>, String> {
    match serde_json::from_str::<serde_json::Value>(value).map_err(|e| e.to_string())? {
        serde_json::Value::Array(items) => items.into_iter().map(|v| match v {
            serde_json::Value::String(s) => Ok(s),
            other => Err(format!("{other} is not a string")),
        }).collect(),
        _ => Err("not a list".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = "# sparsedeform track\n# fps=24.0 points=2 frames=3\n# labels=[\"a\", \"bé\"]\nframe,point,x,y,z,extra\n0,0,1,2,3,q\n2,1,-1.5e-7,0,4,\"q, \"\"r\"\"\"\n";

    #[test]
    fn reads_rows_into_frames_and_leaves_the_rest_invisible() {
        let t = Track::from_csv(GOOD.as_bytes()).unwrap();
        assert_eq!((t.n_frames, t.n_points, t.fps), (3, 2, 24.0));
        assert_eq!(t.labels, Some(vec!["a".to_string(), "bé".to_string()]));
        assert_eq!(t.visible, vec![true, false, false, false, false, true]);
        assert_eq!(t.position(2, 1), [-1.5e-7, 0.0, 4.0]);
        assert!(t.position(1, 0)[0].is_nan());
        // A byte-order mark is text, not part of the first comment.
        let bom = [b"\xef\xbb\xbf".as_slice(), GOOD.as_bytes()].concat();
        let b = Track::from_csv(&bom).unwrap();
        assert_eq!((&b.visible, &b.labels, b.position(2, 1)), (&t.visible, &t.labels, t.position(2, 1)));
    }

    #[test]
    fn bad_files_name_the_problem() {
        let cases: &[(&str, &str)] = &[
            ("fps=30 points=7.5 frames=2", "points '7.5' is not an integer"),
            ("fps=30 points=1 frames=15000000", "claims 15000000 frames × 1 points"),
            ("fps=30 points=99999999999 frames=99999999999", "claims"),
            ("fps=1e309 points=1 frames=1", "fps must be a finite number"),
            ("fps=abc points=1 frames=1", "fps 'abc' is not a number"),
            ("fps=30 points=1 frames=99999999999999999999999", "frames 99999999999999999999999 is too large"),
            ("fps=30 points=0 frames=1", "at least 1"),
        ];
        for (head, want) in cases {
            let text = format!("# {head}\nframe,point,x,y,z\n0,0,1,2,3\n");
            let e = Track::from_csv(text.as_bytes()).unwrap_err().to_string();
            assert!(e.contains(want), "{head}: {e}");
        }
        let rows: &[(&str, &str)] = &[
            ("0,5,1,2,3", "line 3: point 5 out of range"),
            ("1,0,1,2,3", "frame 1 out of range"),
            ("0,0,1,2", "expected 5 fields"),
            ("0,0,nan,2,3", "non-finite coordinates"),
            ("0,0,1,2,3\n0,0,1,2,3", "was already given on line 3"),
            ("-1,0,1,2,3", "frame -1 out of range"),
            ("0.5,0,1,2,3", "frame '0.5' is not an integer"),
        ];
        for (row, want) in rows {
            let text = format!("# fps=30 points=2 frames=1\nframe,point,x,y,z\n{row}\n");
            let e = Track::from_csv(text.as_bytes()).unwrap_err().to_string();
            assert!(e.contains(want), "{row}: {e}");
        }
        assert!(Track::from_csv(b"\xff\xfe").unwrap_err().to_string().contains("not UTF-8"));
        assert!(Track::from_csv(b"frame,point,x,y,z\n").unwrap_err().to_string().contains("fps missing"));
        let e = Track::from_csv(b"# fps=1 points=2 frames=1\n# labels=[\"a\"]\nframe,point,x,y,z\n").unwrap_err().to_string();
        assert!(e.contains("line 2: 1 labels for 2 points"), "{e}");
        let e = Track::from_csv(b"# fps=1 points=2 frames=1\n# labels=[[[\nframe,point,x,y,z\n").unwrap_err().to_string();
        assert!(e.contains("not a JSON list"), "{e}");
    }

    #[test]
    fn validate_checks_shapes_and_finiteness() {
        let mut t = Track::from_csv(GOOD.as_bytes()).unwrap();
        t.validate().unwrap();
        t.positions[5][0] = f64::INFINITY;
        assert!(t.validate().unwrap_err().to_string().contains("frame 2 point 1 is visible"));
        t.positions.pop();
        assert!(t.validate().unwrap_err().to_string().contains("5 positions"));
        t.n_frames = usize::MAX;
        assert!(t.validate().unwrap_err().to_string().contains("impossible size"));
    }
}
