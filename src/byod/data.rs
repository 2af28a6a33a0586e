//! Data files: one transition per line, as JSON Lines (`.jsonl`, `.ndjson`) or CSV (`.csv`).
//!
//! **JSON Lines.** Each non-blank line is an object with the ids of the objects involved (in
//! the network's order, e.g. bottom to top), each object's features, the transition's features
//! by name and the outcome:
//!
//! ```text
//! {"objects": ["ball-3"], "angle": 0.81, "spin": -2.5, "outcome": 1.93}
//! {"objects": [{"id": "b1", "dx": 0.1, "x": 0.0}, {"id": "b7", "dx": 0.12, "x": 0.02}], "outcome": 1}
//! ```
//!
//! An object is a string id when the model has no per-object features, else an object with
//! `"id"` and every per-object feature. Unknown or repeated keys are errors.
//!
//! **CSV.** A header row names the columns: `objects`, `outcome`, the transition features and
//! the per-object features, in any order. A row lists the ids separated by `;` and, for each
//! per-object feature, one value per object separated by `;` in the same order:
//!
//! ```text
//! objects,dx,x,outcome
//! b1;b7,0.1;0.12,0.0;0.02,1
//! ```
//!
//! Cells may be double-quoted (`""` is a quote inside). Outcomes are numbers (`0`/`1` — or
//! `true`/`false` — for a Bernoulli model). A file of candidates leaves the outcome out (an
//! empty cell or no column in CSV, no key in JSON Lines).
//!
//! ```
//! use ofm::byod::{DataFormat, Dataset, OutcomeRule, Schema};
//! use ofm::dsl::network::ObjectCount;
//! use std::path::Path;
//!
//! let schema = Schema {
//!     transition: vec![],
//!     object: vec!["dx".into(), "x".into()],
//!     objects: ObjectCount::Between { min: 2, max: 5 },
//!     binary: true,
//! };
//! let csv = "objects,dx,x,outcome\nb1;b7,0.1;0.12,0.0;0.02,1\nb7;b2,0.12;0.3,0;x,0\n";
//! let err = Dataset::parse(csv.as_bytes(), Path::new("towers.csv"), DataFormat::Csv,
//!                          &schema, OutcomeRule::Required).unwrap_err();
//! assert_eq!(err.to_string(), "towers.csv:3: field \"objects[1].x\": \"x\" is not a number");
//!
//! let fixed = csv.replace(";x", ";0.05");
//! let data = Dataset::parse(fixed.as_bytes(), Path::new("towers.csv"), DataFormat::Csv,
//!                           &schema, OutcomeRule::Required)?;
//! assert_eq!(data.ids_in_order(), ["b1", "b7", "b2"]);
//! assert_eq!(data.rows[1].object_features, [0.12, 0.0, 0.3, 0.05]);
//! # Ok::<(), ofm::byod::ByodError>(())
//! ```
//!
//! Every error names the file, the 1-based line and the field (`objects[1].dx`, `angle`).
//! Object ids are non-empty strings without surrounding white space, control characters or
//! `;`; a transition names each object at most once.

use super::json::StrictValue;
use super::spec::{Spec, count_name};
use super::{ByodError, decode, read_bytes};
use ofm_dsl::model::Transition;
use ofm_dsl::network::ObjectCount;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// How a data file is written; chosen by its extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataFormat {
    /// One JSON object per line (`.jsonl`, `.ndjson`).
    JsonLines,
    /// Comma-separated values with a header row (`.csv`).
    Csv,
}

impl DataFormat {
    /// The format of a file by its extension (case-insensitive).
    pub fn from_path(path: &Path) -> Result<Self, ByodError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("jsonl" | "ndjson") => Ok(DataFormat::JsonLines),
            Some("csv") => Ok(DataFormat::Csv),
            other => Err(ByodError::Usage {
                option: "data",
                reason: format!(
                    "{}: unknown data format {:?}; name the file *.jsonl, *.ndjson or *.csv",
                    path.display(),
                    other.unwrap_or("")
                ),
            }),
        }
    }
}

/// What a data file must contain, from the model specification.
#[derive(Clone, Debug, PartialEq)]
pub struct Schema {
    /// Per-transition feature names.
    pub transition: Vec<String>,
    /// Per-object feature names.
    pub object: Vec<String>,
    /// Objects per transition.
    pub objects: ObjectCount,
    /// Whether outcomes are 0/1.
    pub binary: bool,
}

impl Schema {
    /// The schema of a (validated) specification; `origin` names the spec in errors.
    pub fn of(spec: &Spec, origin: &Path) -> Result<Self, ByodError> {
        Ok(Schema {
            transition: spec.features.transition.clone(),
            object: spec.features.object.clone(),
            objects: spec.object_count(origin)?,
            binary: spec.is_binary(),
        })
    }
}

/// Whether each transition must carry an outcome.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutcomeRule {
    /// Training and adaptation data.
    Required,
    /// Candidates and prediction inputs (an outcome, if given, is read).
    Optional,
}

/// One transition as read, before its object ids are mapped to indices.
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    /// The 1-based line in the file.
    pub line: usize,
    /// Object ids in the transition's order.
    pub ids: Vec<String>,
    /// Transition features in the schema's order.
    pub globals: Vec<f64>,
    /// Per-object features, row-major `ids × features`.
    pub object_features: Vec<f64>,
    /// The outcome, if given.
    pub outcome: Option<f64>,
}

impl Row {
    /// The transition with these object indices (an absent outcome becomes 0, a valid value
    /// for every likelihood: the engines that read such rows ignore it).
    pub fn transition(&self, objects: Vec<usize>) -> Transition {
        Transition {
            objects,
            object_features: self.object_features.clone(),
            globals: self.globals.clone(),
            outcome: self.outcome.unwrap_or(0.0),
        }
    }
}

/// The transitions of one file.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// The file (names it in errors).
    pub path: PathBuf,
    /// Its transitions in file order.
    pub rows: Vec<Row>,
}

impl Dataset {
    /// Reads a data file, its format chosen by extension.
    pub fn load(path: &Path, schema: &Schema, rule: OutcomeRule) -> Result<Self, ByodError> {
        let format = DataFormat::from_path(path)?;
        Self::parse(&read_bytes(path)?, path, format, schema, rule)
    }

    /// Parses data; `origin` names the file in errors.
    pub fn parse(
        bytes: &[u8],
        origin: &Path,
        format: DataFormat,
        schema: &Schema,
        rule: OutcomeRule,
    ) -> Result<Self, ByodError> {
        let text = decode(bytes, origin)?;
        let mut reader = Reader {
            origin,
            schema,
            rule,
        };
        let rows = match format {
            DataFormat::JsonLines => reader.json_lines(text)?,
            DataFormat::Csv => reader.csv(text)?,
        };
        Ok(Dataset {
            path: origin.to_owned(),
            rows,
        })
    }

    /// Errors unless the file has at least one transition.
    pub fn require_rows(&self) -> Result<(), ByodError> {
        if self.rows.is_empty() {
            Err(ByodError::field(
                &self.path,
                None,
                "objects",
                "the file holds no transitions",
            ))
        } else {
            Ok(())
        }
    }

    /// Object ids in order of first appearance: the id table of a training file.
    pub fn ids_in_order(&self) -> Vec<String> {
        let mut seen = std::collections::HashSet::new();
        let mut ids = Vec::new();
        for r in &self.rows {
            for id in &r.ids {
                if seen.insert(id.as_str()) {
                    ids.push(id.clone());
                }
            }
        }
        ids
    }

    /// The transitions with ids mapped through `ids`; an id it does not know is an error
    /// naming the line and the object.
    pub fn transitions(&self, ids: &IdMap) -> Result<Vec<Transition>, ByodError> {
        self.rows
            .iter()
            .map(|r| {
                let objects = r
                    .ids
                    .iter()
                    .enumerate()
                    .map(|(i, id)| {
                        ids.index(id).ok_or_else(|| {
                            ByodError::field(
                                &self.path,
                                Some(r.line),
                                format!("objects[{i}]"),
                                ids.unknown_reason(id),
                            )
                        })
                    })
                    .collect::<Result<Vec<usize>, ByodError>>()?;
                Ok(r.transition(objects))
            })
            .collect()
    }

    /// The one object of an adaptation file that is not in `table`: every transition must
    /// involve it, and no other id may be unknown.
    pub fn new_object(&self, table: &[String]) -> Result<String, ByodError> {
        let known: std::collections::HashSet<&str> = table.iter().map(String::as_str).collect();
        let mut new: Option<&str> = None;
        for r in &self.rows {
            for (i, id) in r.ids.iter().enumerate() {
                if known.contains(id.as_str()) {
                    continue;
                }
                match new {
                    None => new = Some(id),
                    Some(first) if first == id => {}
                    Some(first) => {
                        return Err(ByodError::field(
                            &self.path,
                            Some(r.line),
                            format!("objects[{i}]"),
                            format!(
                                "a second object {id:?} that is not a training object (the \
                                 new object is {first:?}); an adaptation file is about one \
                                 new object"
                            ),
                        ));
                    }
                }
            }
        }
        let Some(new) = new else {
            return Err(ByodError::field(
                &self.path,
                None,
                "objects",
                format!(
                    "every object is one of the model's {} training objects; an adaptation \
                     file is about one object the model has not seen",
                    table.len()
                ),
            ));
        };
        self.require_object(new)?;
        Ok(new.to_owned())
    }

    /// Errors unless every transition involves `id`.
    pub fn require_object(&self, id: &str) -> Result<(), ByodError> {
        match self.rows.iter().find(|r| !r.ids.iter().any(|x| x == id)) {
            Some(r) => Err(ByodError::field(
                &self.path,
                Some(r.line),
                "objects",
                format!("the transition does not involve the new object {id:?}"),
            )),
            None => Ok(()),
        }
    }
}

/// Object ids → indices: the model's training objects, and possibly one new object (with index
/// `table.len()`).
#[derive(Clone, Debug)]
pub struct IdMap {
    index: HashMap<String, usize>,
    known: usize,
    new: Option<String>,
}

impl IdMap {
    /// The training objects only.
    pub fn training(table: &[String]) -> Self {
        IdMap {
            index: table
                .iter()
                .enumerate()
                .map(|(i, id)| (id.clone(), i))
                .collect(),
            known: table.len(),
            new: None,
        }
    }

    /// The training objects and a new object after them.
    pub fn with_new(table: &[String], new: &str) -> Self {
        let mut m = Self::training(table);
        m.index.insert(new.to_owned(), table.len());
        m.new = Some(new.to_owned());
        m
    }

    /// The index of `id`.
    pub fn index(&self, id: &str) -> Option<usize> {
        self.index.get(id).copied()
    }

    /// The new object's index, if there is one.
    pub fn new_index(&self) -> Option<usize> {
        self.new.as_ref().map(|_| self.known)
    }

    fn unknown_reason(&self, id: &str) -> String {
        match &self.new {
            None => format!(
                "unknown object id {id:?}: not one of the model's {} training objects (give a \
                 posterior file for a new object)",
                self.known
            ),
            Some(new) => format!(
                "unknown object id {id:?}: neither one of the model's {} training objects nor \
                 the posterior's object {new:?}",
                self.known
            ),
        }
    }
}

struct Reader<'a> {
    origin: &'a Path,
    schema: &'a Schema,
    rule: OutcomeRule,
}

/// Values of one object entry before checks.
struct ObjectEntry {
    id: String,
    features: Vec<f64>,
}

impl Reader<'_> {
    fn err(&self, line: usize, field: impl Into<String>, reason: impl Into<String>) -> ByodError {
        ByodError::field(self.origin, Some(line), field, reason)
    }

    fn syntax(&self, line: usize, column: usize, message: impl Into<String>) -> ByodError {
        ByodError::Syntax {
            path: self.origin.to_owned(),
            line,
            column,
            message: message.into(),
        }
    }

    fn check_count(&self, line: usize, n: usize) -> Result<(), ByodError> {
        if n == 0 {
            return Err(self.err(line, "objects", "a transition involves at least one object"));
        }
        if !self.schema.objects.admits(n) {
            return Err(self.err(
                line,
                "objects",
                format!(
                    "{n} objects; the model takes {}",
                    count_name(self.schema.objects)
                ),
            ));
        }
        Ok(())
    }

    fn check_id(
        &self,
        line: usize,
        field: &str,
        id: &str,
        seen: &[String],
    ) -> Result<(), ByodError> {
        let reason = if id.is_empty() {
            Some("an object id must not be empty".to_owned())
        } else if id.trim() != id {
            Some(format!("object id {id:?} has surrounding white space"))
        } else if id.chars().any(|c| c.is_control() || c == ';') {
            Some(format!(
                "object id {id:?} contains a control character or ';'"
            ))
        } else if seen.iter().any(|s| s == id) {
            Some(format!("object {id:?} appears twice in one transition"))
        } else {
            None
        };
        match reason {
            Some(r) => Err(self.err(line, field, r)),
            None => Ok(()),
        }
    }

    fn check_outcome(&self, line: usize, y: f64) -> Result<f64, ByodError> {
        if !y.is_finite() {
            return Err(self.err(line, "outcome", format!("{y} is not finite")));
        }
        if self.schema.binary && y != 0.0 && y != 1.0 {
            return Err(self.err(
                line,
                "outcome",
                format!("{y}; the model's outcome is binary (0 or 1)"),
            ));
        }
        Ok(y)
    }

    fn finite(&self, line: usize, field: &str, v: f64) -> Result<f64, ByodError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(line, field, format!("{v} is not finite")))
        }
    }

    // ---------------------------------------------------------------------------------
    // JSON Lines

    fn json_lines(&mut self, text: &str) -> Result<Vec<Row>, ByodError> {
        let mut rows = Vec::new();
        for (i, raw) in text.split('\n').enumerate() {
            let line = i + 1;
            let raw = raw.strip_suffix('\r').unwrap_or(raw);
            if raw.trim().is_empty() {
                continue;
            }
            let value = super::json::parse(raw).map_err(|e| {
                // JSON numbers beyond f64 (1e999) fail in the parser; name their field.
                let message = match key_before(raw, e.column) {
                    Some(key) if e.message.contains("out of range") => {
                        format!("{} (field {key:?}: not a finite number)", e.message)
                    }
                    _ => e.message,
                };
                self.syntax(line, e.column, message)
            })?;
            rows.push(self.json_row(line, &value)?);
        }
        Ok(rows)
    }

    fn json_number(&self, line: usize, field: &str, v: &StrictValue) -> Result<f64, ByodError> {
        match v {
            StrictValue::Number(n) => {
                let x = n.as_f64().unwrap_or(f64::NAN);
                self.finite(line, field, x)
            }
            other => Err(self.err(
                line,
                field,
                format!("expected a number, found {}", other.kind()),
            )),
        }
    }

    fn json_row(&self, line: usize, value: &StrictValue) -> Result<Row, ByodError> {
        let StrictValue::Object(entries) = value else {
            return Err(self.err(
                line,
                "(line)",
                format!("expected a JSON object, found {}", value.kind()),
            ));
        };
        let s = self.schema;
        let mut globals: Vec<Option<f64>> = vec![None; s.transition.len()];
        let mut objects: Option<Vec<ObjectEntry>> = None;
        let mut outcome = None;
        for (key, v) in entries {
            if key == "objects" {
                objects = Some(self.json_objects(line, v)?);
            } else if key == "outcome" {
                outcome = Some(match v {
                    StrictValue::Bool(b) if s.binary => f64::from(u8::from(*b)),
                    StrictValue::Null if self.rule == OutcomeRule::Optional => {
                        outcome = None;
                        continue;
                    }
                    other => self.json_number(line, "outcome", other)?,
                });
            } else if let Some(j) = s.transition.iter().position(|n| n == key) {
                globals[j] = Some(self.json_number(line, key, v)?);
            } else if s.object.iter().any(|n| n == key) {
                return Err(self.err(
                    line,
                    key.as_str(),
                    "a per-object feature: give it inside each entry of \"objects\"",
                ));
            } else {
                return Err(self.err(line, key.as_str(), self.unknown_key_reason()));
            }
        }
        let objects = objects.ok_or_else(|| self.err(line, "objects", "missing"))?;
        let globals = globals
            .into_iter()
            .zip(&s.transition)
            .map(|(v, name)| v.ok_or_else(|| self.err(line, name.as_str(), "missing")))
            .collect::<Result<Vec<f64>, _>>()?;
        let outcome = match outcome {
            Some(y) => Some(self.check_outcome(line, y)?),
            None if self.rule == OutcomeRule::Required => {
                return Err(self.err(line, "outcome", "missing"));
            }
            None => None,
        };
        let mut ids = Vec::with_capacity(objects.len());
        let mut object_features = Vec::with_capacity(objects.len() * s.object.len());
        for o in objects {
            ids.push(o.id);
            object_features.extend(o.features);
        }
        Ok(Row {
            line,
            ids,
            globals,
            object_features,
            outcome,
        })
    }

    fn unknown_key_reason(&self) -> String {
        let s = self.schema;
        let mut expected: Vec<&str> = vec!["objects", "outcome"];
        expected.extend(s.transition.iter().map(String::as_str));
        format!("unknown field; a transition has {expected:?}")
    }

    fn json_objects(&self, line: usize, v: &StrictValue) -> Result<Vec<ObjectEntry>, ByodError> {
        let StrictValue::Array(items) = v else {
            return Err(self.err(
                line,
                "objects",
                format!("expected an array of objects, found {}", v.kind()),
            ));
        };
        self.check_count(line, items.len())?;
        let s = self.schema;
        let mut out: Vec<ObjectEntry> = Vec::with_capacity(items.len());
        let mut seen: Vec<String> = Vec::with_capacity(items.len());
        for (i, item) in items.iter().enumerate() {
            let at = format!("objects[{i}]");
            let entry = match item {
                StrictValue::String(id) if s.object.is_empty() => ObjectEntry {
                    id: id.clone(),
                    features: Vec::new(),
                },
                StrictValue::String(_) => {
                    return Err(self.err(
                        line,
                        at,
                        format!(
                            "expected {{\"id\": …, {}}}: the model has per-object features",
                            s.object
                                .iter()
                                .map(|n| format!("{n:?}: …"))
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ));
                }
                StrictValue::Object(fields) => {
                    let mut id = None;
                    let mut features: Vec<Option<f64>> = vec![None; s.object.len()];
                    for (key, fv) in fields {
                        let fat = format!("{at}.{key}");
                        if key == "id" {
                            match fv {
                                StrictValue::String(x) => id = Some(x.clone()),
                                other => {
                                    return Err(self.err(
                                        line,
                                        fat,
                                        format!("expected a string id, found {}", other.kind()),
                                    ));
                                }
                            }
                        } else if let Some(j) = s.object.iter().position(|n| n == key) {
                            features[j] = Some(self.json_number(line, &fat, fv)?);
                        } else {
                            return Err(self.err(
                                line,
                                fat,
                                format!("unknown field; an object has \"id\" and {:?}", s.object),
                            ));
                        }
                    }
                    let id = id.ok_or_else(|| self.err(line, format!("{at}.id"), "missing"))?;
                    let features = features
                        .into_iter()
                        .zip(&s.object)
                        .map(|(v, n)| {
                            v.ok_or_else(|| self.err(line, format!("{at}.{n}"), "missing"))
                        })
                        .collect::<Result<Vec<f64>, _>>()?;
                    ObjectEntry { id, features }
                }
                other => {
                    return Err(self.err(
                        line,
                        at,
                        format!("expected a string id or an object, found {}", other.kind()),
                    ));
                }
            };
            self.check_id(line, &format!("objects[{i}]"), &entry.id, &seen)?;
            seen.push(entry.id.clone());
            out.push(entry);
        }
        Ok(out)
    }

    // ---------------------------------------------------------------------------------
    // CSV

    fn csv(&mut self, text: &str) -> Result<Vec<Row>, ByodError> {
        let mut lines = text
            .split('\n')
            .enumerate()
            .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
            .filter(|(_, l)| !l.trim().is_empty());
        let Some((header_line, header)) = lines.next() else {
            return Ok(Vec::new());
        };
        let columns = self.csv_header(header_line, header)?;
        let mut rows = Vec::new();
        for (line, raw) in lines {
            let cells = split_csv(raw).map_err(|(col, m)| self.syntax(line, col, m))?;
            if cells.len() != columns.len() {
                return Err(self.syntax(
                    line,
                    0,
                    format!(
                        "{} cells, the header (line {header_line}) has {} columns",
                        cells.len(),
                        columns.len()
                    ),
                ));
            }
            rows.push(self.csv_row(line, &columns, &cells)?);
        }
        Ok(rows)
    }

    fn csv_header(&self, line: usize, header: &str) -> Result<Vec<Column>, ByodError> {
        let cells = split_csv(header).map_err(|(col, m)| self.syntax(line, col, m))?;
        let s = self.schema;
        let mut columns: Vec<Column> = Vec::with_capacity(cells.len());
        for name in &cells {
            let name = name.trim();
            let column = if name == "objects" {
                Column::Objects
            } else if name == "outcome" {
                Column::Outcome
            } else if let Some(j) = s.transition.iter().position(|n| n == name) {
                Column::Transition(j)
            } else if let Some(j) = s.object.iter().position(|n| n == name) {
                Column::Object(j)
            } else {
                return Err(self.err(
                    line,
                    name,
                    format!(
                        "unknown column; the model's columns are objects, outcome, {:?} and {:?}",
                        s.transition, s.object
                    ),
                ));
            };
            if columns.contains(&column) {
                return Err(self.err(line, name, "column given twice"));
            }
            columns.push(column);
        }
        let required = std::iter::once(("objects", Column::Objects))
            .chain(
                s.transition
                    .iter()
                    .enumerate()
                    .map(|(j, n)| (n.as_str(), Column::Transition(j))),
            )
            .chain(
                s.object
                    .iter()
                    .enumerate()
                    .map(|(j, n)| (n.as_str(), Column::Object(j))),
            )
            .chain((self.rule == OutcomeRule::Required).then_some(("outcome", Column::Outcome)));
        for (name, c) in required {
            if !columns.contains(&c) {
                return Err(self.err(line, name, "missing column"));
            }
        }
        Ok(columns)
    }

    fn csv_number(&self, line: usize, field: &str, cell: &str) -> Result<f64, ByodError> {
        let cell = cell.trim();
        if cell.is_empty() {
            return Err(self.err(line, field, "missing value"));
        }
        let v: f64 = cell
            .parse()
            .map_err(|_| self.err(line, field, format!("{cell:?} is not a number")))?;
        self.finite(line, field, v)
    }

    fn csv_row(&self, line: usize, columns: &[Column], cells: &[String]) -> Result<Row, ByodError> {
        let s = self.schema;
        let mut ids: Vec<String> = Vec::new();
        let mut globals = vec![0.0; s.transition.len()];
        let mut outcome = None;
        // Ids first: per-object cells are checked against their count.
        for (c, cell) in columns.iter().zip(cells) {
            if *c == Column::Objects {
                let parts: Vec<&str> = if cell.trim().is_empty() {
                    Vec::new()
                } else {
                    cell.split(';').map(str::trim).collect()
                };
                self.check_count(line, parts.len())?;
                for (i, id) in parts.iter().enumerate() {
                    self.check_id(line, &format!("objects[{i}]"), id, &ids)?;
                    ids.push((*id).to_owned());
                }
            }
        }
        let mut object_features = vec![0.0; ids.len() * s.object.len()];
        for (c, cell) in columns.iter().zip(cells) {
            match *c {
                Column::Objects => {}
                Column::Transition(j) => {
                    globals[j] = self.csv_number(line, &s.transition[j], cell)?;
                }
                Column::Object(j) => {
                    let name = &s.object[j];
                    let parts: Vec<&str> = cell.split(';').collect();
                    if parts.len() != ids.len() {
                        return Err(self.err(
                            line,
                            name.as_str(),
                            format!(
                                "{} values for {} objects (separate one value per object with ';')",
                                parts.len(),
                                ids.len()
                            ),
                        ));
                    }
                    for (k, p) in parts.iter().enumerate() {
                        object_features[k * s.object.len() + j] =
                            self.csv_number(line, &format!("objects[{k}].{name}"), p)?;
                    }
                }
                Column::Outcome => {
                    let t = cell.trim();
                    outcome = match t {
                        "" => None,
                        "true" if s.binary => Some(1.0),
                        "false" if s.binary => Some(0.0),
                        _ => Some(self.check_outcome(line, self.csv_number(line, "outcome", t)?)?),
                    };
                }
            }
        }
        if outcome.is_none() && self.rule == OutcomeRule::Required {
            return Err(self.err(line, "outcome", "missing value"));
        }
        Ok(Row {
            line,
            ids,
            globals,
            object_features,
            outcome,
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Column {
    Objects,
    Outcome,
    Transition(usize),
    Object(usize),
}

/// The key of the `"key": value` pair that ends before 1-based column `column` of `line`, if
/// there is one (a best effort for naming the field of a number the parser rejected).
fn key_before(line: &str, column: usize) -> Option<String> {
    let end = line
        .char_indices()
        .nth(column.saturating_sub(1))
        .map_or(line.len(), |(i, _)| i);
    let prefix = &line[..end];
    let colon = prefix.rfind(':')?;
    let before = prefix[..colon].trim_end().strip_suffix('"')?;
    let start = before.rfind('"')?;
    Some(before[start + 1..].to_owned())
}

/// Splits one CSV record into cells; `""` inside a quoted cell is a quote. Errors carry the
/// 1-based column.
fn split_csv(line: &str) -> Result<Vec<String>, (usize, String)> {
    let mut cells = Vec::new();
    let mut cell = String::new();
    let mut chars = line.char_indices().peekable();
    let mut quoted = false;
    let mut after_quote = false;
    while let Some((i, c)) = chars.next() {
        if quoted {
            if c == '"' {
                if chars.peek().is_some_and(|&(_, n)| n == '"') {
                    chars.next();
                    cell.push('"');
                } else {
                    quoted = false;
                    after_quote = true;
                }
            } else {
                cell.push(c);
            }
        } else if c == ',' {
            cells.push(std::mem::take(&mut cell));
            after_quote = false;
        } else if after_quote {
            if !c.is_whitespace() {
                return Err((i + 1, format!("unexpected {c:?} after a closing quote")));
            }
        } else if c == '"' && cell.trim().is_empty() {
            cell.clear();
            quoted = true;
        } else {
            cell.push(c);
        }
    }
    if quoted {
        return Err((line.len() + 1, "unterminated quoted cell".into()));
    }
    cells.push(cell);
    Ok(cells)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn throwing() -> Schema {
        Schema {
            transition: vec!["angle".into(), "spin".into()],
            object: vec![],
            objects: ObjectCount::Exactly(1),
            binary: false,
        }
    }

    fn stacking() -> Schema {
        Schema {
            transition: vec![],
            object: vec!["dx".into(), "x".into()],
            objects: ObjectCount::Between { min: 2, max: 5 },
            binary: true,
        }
    }

    fn parse(text: &str, format: DataFormat, schema: &Schema) -> Result<Dataset, ByodError> {
        Dataset::parse(
            text.as_bytes(),
            Path::new("d"),
            format,
            schema,
            OutcomeRule::Required,
        )
    }

    fn where_(e: &ByodError) -> (Option<usize>, String) {
        match e {
            ByodError::Field { line, field, .. } => (*line, field.clone()),
            ByodError::Syntax { line, .. } => (Some(*line), "(syntax)".into()),
            other => panic!("{other}"),
        }
    }

    #[test]
    fn json_lines_and_csv_read_the_same_transitions() {
        let jsonl = "{\"objects\": [{\"id\": \"b1\", \"dx\": 0.1, \"x\": 0}, {\"id\": \"b7\", \"x\": 0.02, \"dx\": 0.12}], \"outcome\": true}\n\n{\"outcome\": 0, \"objects\": [{\"id\": \"b7\", \"dx\": 0.12, \"x\": 0.0}, {\"id\": \"b2\", \"dx\": 0.3, \"x\": -1}]}\n";
        let csv = "x,objects,outcome,dx\r\n0;0.02,b1;b7,1,0.1;0.12\r\n\r\n\"0.0; -1\",\" b7 ; b2\",false,0.12;0.3\r\n";
        let a = parse(jsonl, DataFormat::JsonLines, &stacking()).unwrap();
        let b = parse(csv, DataFormat::Csv, &stacking()).unwrap();
        assert_eq!(a.rows.len(), 2);
        assert_eq!(a.rows[1].line, 3);
        assert_eq!(b.rows[1].line, 4);
        for (r, s) in a.rows.iter().zip(&b.rows) {
            assert_eq!(r.ids, s.ids);
            assert_eq!(r.object_features, s.object_features);
            assert_eq!(r.outcome, s.outcome);
        }
        assert_eq!(a.rows[0].object_features, vec![0.1, 0.0, 0.12, 0.02]);
        assert_eq!(a.ids_in_order(), vec!["b1", "b7", "b2"]);
    }

    #[test]
    fn errors_name_line_and_field() {
        let s = throwing();
        let ok = "{\"objects\": [\"a\"], \"angle\": 0.5, \"spin\": 1, \"outcome\": 2}\n";
        let cases: Vec<(String, (Option<usize>, &str))> = vec![
            (
                format!("{ok}{{\"objects\": [\"a\"], \"angle\": 0.5, \"outcome\": 2}}"),
                (Some(2), "spin"),
            ),
            (
                format!(
                    "{ok}{{\"objects\": [\"a\"], \"angle\": \"x\", \"spin\": 1, \"outcome\": 2}}"
                ),
                (Some(2), "angle"),
            ),
            (
                format!(
                    "{ok}{{\"objects\": [\"a\", \"b\"], \"angle\": 1, \"spin\": 1, \"outcome\": 2}}"
                ),
                (Some(2), "objects"),
            ),
            (
                format!(
                    "{ok}{{\"objects\": [\"a\"], \"angle\": 1, \"spin\": 1, \"outcome\": 2, \"speed\": 3}}"
                ),
                (Some(2), "speed"),
            ),
            (
                format!("{ok}{{\"objects\": [\"a\"], \"angle\": 1, \"spin\": 1}}"),
                (Some(2), "outcome"),
            ),
            (
                format!(
                    "{ok}{{\"objects\": [\"a\"], \"angle\": 1, \"spin\": 1e999, \"outcome\": 1}}"
                ),
                (Some(2), "(syntax)"),
            ),
            (
                format!("{ok}{{\"objects\": [\"a\"], \"angle\": 1, \"angle\": 1, \"outcome\": 1}}"),
                (Some(2), "(syntax)"),
            ),
            (
                format!("{ok}{{\"objects\": [\"a\"], \"angle\": 1, \"spin\": 1, \"outc"),
                (Some(2), "(syntax)"),
            ),
            (
                format!("{ok}{{\"objects\": [\"\"], \"angle\": 1, \"spin\": 1, \"outcome\": 1}}"),
                (Some(2), "objects[0]"),
            ),
        ];
        for (text, expected) in cases {
            let e = parse(&text, DataFormat::JsonLines, &s).unwrap_err();
            assert_eq!(where_(&e), (expected.0, expected.1.to_owned()), "{e}");
            assert!(e.to_string().starts_with("d:2"), "{e}");
        }
        let s = stacking();
        let head = "objects,dx,x,outcome\n";
        let cases: Vec<(String, (Option<usize>, &str))> = vec![
            (
                format!("{head}a;b,0.1;0.2,0;nan,1"),
                (Some(2), "objects[1].x"),
            ),
            (format!("{head}a;b,0.1,0;1,1"), (Some(2), "dx")),
            (format!("{head}a;a,0.1;0.2,0;1,1"), (Some(2), "objects[1]")),
            (format!("{head}a;b,0.1;0.2,0;1,0.5"), (Some(2), "outcome")),
            (format!("{head}a;b,0.1;0.2,0;1"), (Some(2), "(syntax)")),
            (format!("{head}a,0.1,0,1"), (Some(2), "objects")),
            ("objects,dx,x,outcome,mass\n".to_owned(), (Some(1), "mass")),
            ("objects,dx,outcome\n".to_owned(), (Some(1), "x")),
            (format!("{head}\"a;b,0.1;0.2,0;1,1"), (Some(2), "(syntax)")),
        ];
        for (text, expected) in cases {
            let e = parse(&text, DataFormat::Csv, &s).unwrap_err();
            assert_eq!(where_(&e), (expected.0, expected.1.to_owned()), "{e}");
        }
    }

    #[test]
    fn ids_resolve_against_the_training_table_and_one_new_object() {
        let s = throwing();
        let text = "{\"objects\": [\"new\"], \"angle\": 0.5, \"spin\": 1, \"outcome\": 2}\n{\"objects\": [\"new\"], \"angle\": 0.5, \"spin\": 1, \"outcome\": 2}";
        let d = parse(text, DataFormat::JsonLines, &s).unwrap();
        let table = vec!["a".to_owned(), "b".to_owned()];
        assert!(d.transitions(&IdMap::training(&table)).is_err());
        let new = d.new_object(&table).unwrap();
        assert_eq!(new, "new");
        let t = d.transitions(&IdMap::with_new(&table, &new)).unwrap();
        assert_eq!(t[0].objects, vec![2]);
        // Two unknown objects in one adaptation file.
        let two = format!(
            "{text}\n{{\"objects\": [\"other\"], \"angle\": 0.5, \"spin\": 1, \"outcome\": 2}}"
        );
        let d = parse(&two, DataFormat::JsonLines, &s).unwrap();
        let e = d.new_object(&table).unwrap_err();
        assert_eq!(where_(&e), (Some(3), "objects[0]".into()));
    }

    #[test]
    fn an_out_of_range_number_names_its_key() {
        let e = parse(
            "{\"objects\": [\"a\"], \"angle\": 1, \"spin\": -1e999, \"outcome\": 1}",
            DataFormat::JsonLines,
            &throwing(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("field \"spin\""), "{e}");
    }

    #[test]
    fn csv_cells_split_with_quotes() {
        assert_eq!(
            split_csv("a,\"b,c\",\"d\"\"e\"").unwrap(),
            vec!["a", "b,c", "d\"e"]
        );
        assert_eq!(split_csv("").unwrap(), vec![""]);
        assert!(split_csv("\"a\"b").is_err());
    }
}
