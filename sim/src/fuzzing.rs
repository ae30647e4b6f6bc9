//! Seeded mutation fuzzing for the readers of outside input (test support, not simulator
//! code; hidden from the docs).
//!
//! # Why
//!
//! Every file the project reads (SUMO networks, town specs and routes, presets, dataset chunks,
//! checkpoints, cached rows) may come from another tool, an older build, a cut copy or a
//! person's editor. A reader must then fail with an error that names the file and what in it
//! is wrong, never panic, hang, allocate what a length field claims, or let a NaN through into
//! the simulation. The integration tests of `sim`, `benchmark` and `agent-core`
//! (`tests/suite/fuzz.rs`) check that property on thousands of mutated copies of real files;
//! this module is the one mutation engine they share.
//!
//! # How
//!
//! Stable Rust has no coverage-guided fuzzer, so the engine is a seeded mutator in the spirit
//! of AFL's deterministic stages: every case `i` of a target draws from its own ChaCha8 stream
//! (seed, target name and `i`), so a run makes the same cases every time, a failing case is
//! reproduced alone with `FUZZ_ONLY=i`, and more cases explore further (`FUZZ_CASES=100000`).
//! Random bytes alone rarely get past a parser's first check, so most mutations are
//! structure-aware and applied to real files: delete or duplicate an XML element or
//! attribute, a TOML or JSON key or array element, a line; replace a value by 1e300, -1, NaN,
//! inf, 2^64, a string where a number goes, an empty table; truncate at an element boundary.
//! Byte-level mutations (bit flips, truncation at every kind of offset, deleted and duplicated
//! ranges, little-endian length fields set to 2^32 − 1) cover the binary formats and whatever
//! the structured ones miss.
//!
//! # The harness
//!
//! [`run`] feeds each case to a worker thread and waits for it with a time budget
//! ([`case_budget`], 10 s by default, `FUZZ_CASE_BUDGET_MS`): a panic (caught with
//! `catch_unwind`), a case that runs past the budget (a hang) or a failed property is a
//! failure, reported with the case number, its mutations and the input saved to a file. With
//! [`TrackingAlloc`] as the test binary's global allocator, a case that asks for more than
//! [`MAX_CASE_ALLOCATION`] bytes at once also fails (an allocation sized from a corrupt
//! length field).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::ops::Range;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Cases per reader when `FUZZ_CASES` is not set.
pub const DEFAULT_CASES: usize = 2000;

/// The base seed when `FUZZ_SEED` is not set.
pub const DEFAULT_SEED: u64 = 0x5eed_f022;

/// The largest single allocation a fuzz case may make [bytes] (with [`TrackingAlloc`]).
pub const MAX_CASE_ALLOCATION: usize = 256 << 20;

fn env_usize(name: &str) -> Option<usize> {
    std::env::var(name).ok()?.trim().parse().ok()
}

/// Cases for a reader whose default is `default`: scaled by `FUZZ_CASES / DEFAULT_CASES`
/// when `FUZZ_CASES` is set (so `FUZZ_CASES=100000` runs 50× every reader's default), at
/// least 1.
pub fn cases(default: usize) -> usize {
    match env_usize("FUZZ_CASES") {
        Some(n) => ((default as u128 * n as u128) / DEFAULT_CASES as u128).max(1) as usize,
        None => default.max(1),
    }
}

/// The base seed: `FUZZ_SEED`, else [`DEFAULT_SEED`].
pub fn base_seed() -> u64 {
    std::env::var("FUZZ_SEED")
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(DEFAULT_SEED)
}

/// The time one case may take before it counts as a hang: `FUZZ_CASE_BUDGET_MS`, else 10 s.
/// Cases take milliseconds (the slowest reader's 2,000 cases run in under 5 s); the margin
/// keeps a loaded CI machine, where the test threads share two cores with other test
/// binaries, from reading a slow case as a hang.
pub fn case_budget() -> Duration {
    Duration::from_millis(env_usize("FUZZ_CASE_BUDGET_MS").unwrap_or(10_000) as u64)
}

// ---- Allocation tracking -------------------------------------------------------------------

static TRACKING: AtomicBool = AtomicBool::new(false);

thread_local! {
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    static TRACKED: Cell<bool> = const { Cell::new(false) };
}

/// A global allocator that records, per fuzz worker thread, the largest single allocation
/// request, so that [`run`] can fail a case that sizes a buffer from a corrupt length field.
/// Install it in a test binary with
/// `#[global_allocator] static A: sim::fuzzing::TrackingAlloc = sim::fuzzing::TrackingAlloc;`.
/// Outside fuzz workers it costs one relaxed atomic load per allocation.
pub struct TrackingAlloc;

#[inline]
fn note(size: usize) {
    if TRACKING.load(Ordering::Relaxed) {
        // `try_with`: thread-locals may be gone while a thread shuts down.
        let _ = TRACKED.try_with(|t| {
            if t.get() {
                let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
            }
        });
    }
}

// SAFETY: every call is forwarded to the system allocator unchanged; the bookkeeping touches
// only const-initialised thread-locals without destructors and never allocates.
unsafe impl GlobalAlloc for TrackingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        System.realloc(ptr, layout, new_size)
    }
}

// ---- The mutator ---------------------------------------------------------------------------

/// Replacement values for numbers in text formats: huge, negative, zero, non-finite, past the
/// integer widths, and not numbers at all.
pub const NUMBERS: &[&str] = &[
    "0",
    "-0",
    "-1",
    "1",
    "-1e300",
    "1e300",
    "1e39",
    "3.4e38",
    "1e-45",
    "1e7",
    "-1e7",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "+inf",
    "2147483647",
    "2147483648",
    "4294967295",
    "4294967296",
    "9007199254740993",
    "9223372036854775807",
    "-9223372036854775808",
    "18446744073709551615",
    "18446744073709551616",
    "1152921504606846976",
    "0x10",
    "1_000",
    "1.5.2",
    "",
    " ",
    "x",
    "true",
    "[]",
];

/// Replacement strings for string values: empty, odd characters, long.
pub const STRINGS: &[&str] = &[
    "", " ", "x", "\u{0}", "..", "/", "é", "'", "\"", "<", "&amp;", "\\", "training", "all",
];

/// Little-endian values written over binary fields (lengths and counts above all).
pub const WORDS: &[u64] = &[
    0,
    1,
    0x7f,
    0xff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_fffe,
    0xffff_ffff,
    0x1_0000_0000,
    1 << 60,
    u64::MAX,
];

/// A typed replacement value for a structured (TOML / JSON) tree.
#[derive(Clone, Debug, PartialEq)]
enum Node {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    /// A raw token written as is (JSON only: NaN, 1e400, 2^64 ...).
    Raw(String),
    Array(Vec<Node>),
    Table(Vec<(String, Node)>),
    Null,
}

impl Node {
    fn from_toml(v: &toml::Value) -> Node {
        match v {
            toml::Value::String(s) => Node::Str(s.clone()),
            toml::Value::Integer(i) => Node::Int(*i),
            toml::Value::Float(f) => Node::Float(*f),
            toml::Value::Boolean(b) => Node::Bool(*b),
            toml::Value::Datetime(d) => Node::Str(d.to_string()),
            toml::Value::Array(a) => Node::Array(a.iter().map(Node::from_toml).collect()),
            toml::Value::Table(t) => Node::Table(
                t.iter()
                    .map(|(k, v)| (k.clone(), Node::from_toml(v)))
                    .collect(),
            ),
        }
    }

    /// `None` for nulls and raw tokens, which TOML cannot hold (the key is dropped).
    fn to_toml(&self) -> Option<toml::Value> {
        Some(match self {
            Node::Bool(b) => toml::Value::Boolean(*b),
            Node::Int(i) => toml::Value::Integer(*i),
            Node::Float(f) => toml::Value::Float(*f),
            Node::Str(s) => toml::Value::String(s.clone()),
            Node::Raw(_) | Node::Null => return None,
            Node::Array(a) => toml::Value::Array(a.iter().filter_map(Node::to_toml).collect()),
            Node::Table(t) => toml::Value::Table(
                t.iter()
                    .filter_map(|(k, v)| Some((k.clone(), v.to_toml()?)))
                    .collect(),
            ),
        })
    }

    fn from_json(v: &serde_json::Value) -> Node {
        match v {
            serde_json::Value::Null => Node::Null,
            serde_json::Value::Bool(b) => Node::Bool(*b),
            serde_json::Value::Number(n) => match n.as_i64() {
                Some(i) => Node::Int(i),
                None => match n.as_u64() {
                    Some(u) => Node::Raw(u.to_string()),
                    None => Node::Float(n.as_f64().unwrap_or(0.0)),
                },
            },
            serde_json::Value::String(s) => Node::Str(s.clone()),
            serde_json::Value::Array(a) => Node::Array(a.iter().map(Node::from_json).collect()),
            serde_json::Value::Object(o) => Node::Table(
                o.iter()
                    .map(|(k, v)| (k.clone(), Node::from_json(v)))
                    .collect(),
            ),
        }
    }

    /// JSON text; non-finite floats and raw tokens are written as tokens no JSON parser takes
    /// (`NaN`, `inf`), which is one of the mutations.
    fn write_json(&self, out: &mut String) {
        match self {
            Node::Null => out.push_str("null"),
            Node::Bool(b) => out.push_str(if *b { "true" } else { "false" }),
            Node::Int(i) => out.push_str(&i.to_string()),
            Node::Float(f) if f.is_finite() => {
                // `{:?}` keeps a decimal point or exponent, so it stays a float.
                out.push_str(&format!("{f:?}"))
            }
            Node::Float(f) => out.push_str(&f.to_string()),
            Node::Raw(r) => out.push_str(r),
            Node::Str(s) => out.push_str(&serde_json::Value::String(s.clone()).to_string()),
            Node::Array(a) => {
                out.push('[');
                for (i, v) in a.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    v.write_json(out);
                }
                out.push(']');
            }
            Node::Table(t) => {
                out.push('{');
                for (i, (k, v)) in t.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    out.push_str(&serde_json::Value::String(k.clone()).to_string());
                    out.push(':');
                    v.write_json(out);
                }
                out.push('}');
            }
        }
    }

    /// Every path in the tree (the root excluded), depth first.
    fn paths(&self, prefix: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
        let children: Vec<&Node> = match self {
            Node::Array(a) => a.iter().collect(),
            Node::Table(t) => t.iter().map(|(_, v)| v).collect(),
            _ => return,
        };
        for (i, c) in children.into_iter().enumerate() {
            prefix.push(i);
            out.push(prefix.clone());
            c.paths(prefix, out);
            prefix.pop();
        }
    }

    /// The parent of `path` and the index in it.
    fn parent_mut(&mut self, path: &[usize]) -> Option<(&mut Node, usize)> {
        let (last, init) = path.split_last()?;
        let mut n = self;
        for &i in init {
            n = match n {
                Node::Array(a) => a.get_mut(i)?,
                Node::Table(t) => &mut t.get_mut(i)?.1,
                _ => return None,
            };
        }
        Some((n, *last))
    }

    /// A readable name of `path` (`data.towns[1].name`).
    fn describe(&self, path: &[usize]) -> String {
        let mut s = String::new();
        let mut n = self;
        for &i in path {
            match n {
                Node::Array(a) => {
                    s.push_str(&format!("[{i}]"));
                    match a.get(i) {
                        Some(c) => n = c,
                        None => break,
                    }
                }
                Node::Table(t) => {
                    let Some((k, c)) = t.get(i) else { break };
                    if !s.is_empty() {
                        s.push('.');
                    }
                    s.push_str(k);
                    n = c;
                }
                _ => break,
            }
        }
        s
    }
}

/// Draws mutations from one case's seeded stream. Each mutation returns the mutated input and
/// appends a description of what it did to [`Mutator::log`].
pub struct Mutator {
    rng: ChaCha8Rng,
    /// What was done to the input, one entry per mutation.
    pub log: Vec<String>,
}

/// The stream of case `case` of target `target` under base seed `seed`.
fn case_rng(seed: u64, target: &str, case: u64) -> ChaCha8Rng {
    let mut d = crate::rng::Digest::default();
    d.u64(seed);
    d.bytes(target.as_bytes());
    d.u64(case);
    ChaCha8Rng::seed_from_u64(crate::rng::mix(d.0))
}

/// Character boundary at or below `i`.
fn floor_char(s: &str, mut i: usize) -> usize {
    i = i.min(s.len());
    while !s.is_char_boundary(i) {
        i -= 1;
    }
    i
}

/// Spans of number-like tokens (`-12.5e3`, `0x1f`, `nan` is not one) in `text`.
pub fn number_spans(text: &str) -> Vec<Range<usize>> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let starts = b[i].is_ascii_digit()
            || ((b[i] == b'-' || b[i] == b'+' || b[i] == b'.')
                && i + 1 < b.len()
                && b[i + 1].is_ascii_digit());
        let after_word = i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
        if starts && !after_word {
            let s = i;
            i += 1;
            while i < b.len()
                && (b[i].is_ascii_alphanumeric()
                    || b[i] == b'.'
                    || b[i] == b'_'
                    || ((b[i] == b'-' || b[i] == b'+') && matches!(b[i - 1], b'e' | b'E')))
            {
                i += 1;
            }
            out.push(s..i);
        } else {
            i += 1;
        }
    }
    out
}

/// Elements and attributes of an XML document, by byte range, for structure-aware mutation.
#[derive(Clone, Debug, Default)]
pub struct XmlMap {
    /// Every element's full range (`<lane .../>` or `<edge ...>...</edge>`), root excluded.
    pub elements: Vec<Range<usize>>,
    /// Every attribute: (full range `name="value"`, value range without quotes).
    pub attributes: Vec<(Range<usize>, Range<usize>)>,
}

impl XmlMap {
    /// The map of `xml` (empty when it does not parse).
    pub fn new(xml: &str) -> Self {
        let mut m = Self::default();
        let Ok(doc) = roxmltree::Document::parse(xml) else {
            return m;
        };
        let root = doc.root_element();
        for n in root.descendants().filter(|n| n.is_element()) {
            if n != root {
                m.elements.push(n.range());
            }
            for a in n.attributes() {
                m.attributes.push((a.range(), a.range_value()));
            }
        }
        m
    }
}

impl Mutator {
    /// The mutator of case `case` of `target` (base seed from [`base_seed`]).
    pub fn new(target: &str, case: u64) -> Self {
        Self {
            rng: case_rng(base_seed(), target, case),
            log: Vec::new(),
        }
    }

    /// The case's random stream, for mutations a test makes itself.
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// Records a mutation a test made itself.
    pub fn note(&mut self, what: impl Into<String>) {
        self.log.push(what.into());
    }

    /// A uniform index below `n` (`n` ≥ 1).
    pub fn below(&mut self, n: usize) -> usize {
        self.rng.random_range(0..n.max(1))
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.rng.random_bool(p.clamp(0.0, 1.0))
    }

    /// One of `items`.
    pub fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[self.below(items.len())]
    }

    /// 1 to `max` mutations (more rarely more).
    pub fn count(&mut self, max: usize) -> usize {
        1 + self.below(max.max(1))
    }

    /// An offset in `0..=len` drawn to hit every kind of place: the ends, just inside them,
    /// the middle, and anywhere.
    pub fn offset(&mut self, len: usize) -> usize {
        match self.below(6) {
            0 => 0,
            1 => len,
            2 => len.saturating_sub(1 + self.below(16)),
            3 => (1 + self.below(16)).min(len),
            4 => len / 2,
            _ => self.below(len + 1),
        }
    }

    /// An interesting replacement for a number.
    pub fn number(&mut self) -> &'static str {
        self.pick(NUMBERS)
    }

    // ---- bytes ----

    /// One byte-level mutation of `data`: truncation, bit flip, random byte, deleted,
    /// duplicated or inserted range, or an interesting little-endian word.
    pub fn bytes(&mut self, data: &[u8]) -> Vec<u8> {
        let mut d = data.to_vec();
        let len = d.len();
        match self.below(8) {
            0 => {
                let at = self.offset(len);
                d.truncate(at);
                self.note(format!("truncate at byte {at} of {len}"));
            }
            1 if len > 0 => {
                let at = self.below(len);
                let bit = self.below(8);
                d[at] ^= 1 << bit;
                self.note(format!("flip bit {bit} of byte {at}"));
            }
            2 if len > 0 => {
                let at = self.below(len);
                let v: u8 = self.rng.random();
                d[at] = v;
                self.note(format!("byte {at} = {v:#04x}"));
            }
            3 if len > 0 => {
                let at = self.below(len);
                let n = (1 + self.below(64)).min(len - at);
                d.drain(at..at + n);
                self.note(format!("delete bytes {at}..{}", at + n));
            }
            4 if len > 0 => {
                let at = self.below(len);
                let n = (1 + self.below(64)).min(len - at);
                let copy = d[at..at + n].to_vec();
                d.splice(at..at, copy);
                self.note(format!("duplicate bytes {at}..{}", at + n));
            }
            5 => {
                let at = self.below(len + 1);
                let n = 1 + self.below(16);
                let ins: Vec<u8> = (0..n).map(|_| self.rng.random()).collect();
                d.splice(at..at, ins);
                self.note(format!("insert {n} random bytes at {at}"));
            }
            _ => {
                let w = self.pick(WORDS);
                let width = if self.chance(0.7) { 4 } else { 8 };
                if len >= width {
                    let at = self.below(len - width + 1);
                    d[at..at + width].copy_from_slice(&w.to_le_bytes()[..width]);
                    self.note(format!("{width}-byte word {w:#x} at {at}"));
                } else {
                    d.extend_from_slice(&w.to_le_bytes()[..width]);
                    self.note(format!("append {width}-byte word {w:#x}"));
                }
            }
        }
        d
    }

    // ---- text ----

    /// One text-level mutation: a line deleted, duplicated, swapped or cut; a number replaced;
    /// a byte-level mutation (kept as text with lossy UTF-8).
    pub fn text(&mut self, text: &str) -> String {
        let lines: Vec<&str> = text.split_inclusive('\n').collect();
        match self.below(7) {
            0 if !lines.is_empty() => {
                let i = self.below(lines.len());
                self.note(format!("delete line {}", i + 1));
                lines
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| *k != i)
                    .map(|(_, l)| *l)
                    .collect()
            }
            1 if !lines.is_empty() => {
                let i = self.below(lines.len());
                self.note(format!("duplicate line {}", i + 1));
                let mut out = String::new();
                for (k, l) in lines.iter().enumerate() {
                    out.push_str(l);
                    if k == i {
                        if !l.ends_with('\n') {
                            out.push('\n');
                        }
                        out.push_str(l);
                    }
                }
                out
            }
            2 if lines.len() >= 2 => {
                let i = self.below(lines.len() - 1);
                self.note(format!("swap lines {} and {}", i + 1, i + 2));
                let mut v: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
                if !v[i + 1].ends_with('\n') {
                    v[i + 1].push('\n');
                }
                v.swap(i, i + 1);
                v.concat()
            }
            3 => {
                let at = floor_char(text, self.offset(text.len()));
                self.note(format!("truncate at byte {at}"));
                text[..at].to_string()
            }
            4 | 5 => self.replace_number(text),
            _ => String::from_utf8_lossy(&self.bytes(text.as_bytes())).into_owned(),
        }
    }

    /// Replaces one number-like token of `text` by an interesting value (or a random text
    /// mutation when there is none).
    pub fn replace_number(&mut self, text: &str) -> String {
        let spans = number_spans(text);
        if spans.is_empty() {
            return String::from_utf8_lossy(&self.bytes(text.as_bytes())).into_owned();
        }
        let r = spans[self.below(spans.len())].clone();
        let v = self.number();
        self.note(format!(
            "number '{}' at byte {} -> '{v}'",
            &text[r.clone()],
            r.start
        ));
        format!("{}{v}{}", &text[..r.start], &text[r.end..])
    }

    // ---- XML ----

    /// One structure-aware XML mutation of `xml` (whose map is `map`): an element deleted,
    /// duplicated or cut; an attribute deleted, duplicated, renamed, or its value replaced
    /// (numbers, points of a shape, ids); else a text mutation.
    pub fn xml(&mut self, xml: &str, map: &XmlMap) -> String {
        let el = |m: &mut Self| m.below(map.elements.len());
        let at = |m: &mut Self| m.below(map.attributes.len());
        match self.below(10) {
            0 if !map.elements.is_empty() => {
                let r = map.elements[el(self)].clone();
                self.note(format!("delete element {}", excerpt(&xml[r.clone()])));
                format!("{}{}", &xml[..r.start], &xml[r.end..])
            }
            1 if !map.elements.is_empty() => {
                let r = map.elements[el(self)].clone();
                self.note(format!("duplicate element {}", excerpt(&xml[r.clone()])));
                format!("{}{}{}", &xml[..r.end], &xml[r.clone()], &xml[r.end..])
            }
            2 if !map.elements.is_empty() => {
                let r = map.elements[el(self)].clone();
                let cut = match self.below(3) {
                    0 => r.start + 1,
                    1 => r.end - 1,
                    _ => r.start + self.below(r.len()),
                };
                let cut = floor_char(xml, cut);
                self.note(format!(
                    "truncate inside element {} at byte {cut}",
                    excerpt(&xml[r])
                ));
                xml[..cut].to_string()
            }
            3 if !map.attributes.is_empty() => {
                let (r, _) = map.attributes[at(self)].clone();
                self.note(format!("delete attribute {}", &xml[r.clone()]));
                format!("{}{}", &xml[..r.start], &xml[r.end..])
            }
            4 if !map.attributes.is_empty() => {
                let (r, _) = map.attributes[at(self)].clone();
                let extra = if self.chance(0.5) {
                    // The same attribute again: a well-formedness error.
                    xml[r.clone()].to_string()
                } else {
                    format!(
                        "{}_x{}",
                        &xml[r.start..r.start + 1],
                        &xml[r.start + 1..r.end]
                    )
                };
                self.note(format!("add attribute {extra}"));
                format!("{} {extra}{}", &xml[..r.end], &xml[r.end..])
            }
            5 if map.attributes.len() >= 2 => {
                // Another attribute's value here: an id where another id (or a number) goes.
                let (full, v) = map.attributes[at(self)].clone();
                let (_, src) = map.attributes[at(self)].clone();
                let new = xml[src].to_string();
                self.note(format!(
                    "attribute {} -> '{}' (copied)",
                    excerpt(&xml[full]),
                    excerpt(&new)
                ));
                format!("{}{new}{}", &xml[..v.start], &xml[v.end..])
            }
            6..=8 if !map.attributes.is_empty() => {
                let (full, v) = map.attributes[at(self)].clone();
                let old = &xml[v.clone()];
                let new = self.attribute_value(old);
                self.note(format!(
                    "attribute {} -> '{}'",
                    excerpt(&xml[full]),
                    excerpt(&new)
                ));
                format!("{}{new}{}", &xml[..v.start], &xml[v.end..])
            }
            _ => self.text(xml),
        }
    }

    /// A replacement for an attribute value: for shapes (`x,y x,y`) a point dropped,
    /// duplicated or one coordinate replaced; for numbers an interesting number; else a
    /// string, or a number where a name was.
    fn attribute_value(&mut self, old: &str) -> String {
        if old.contains(',') && self.chance(0.8) {
            let mut pts: Vec<String> = old.split_whitespace().map(str::to_string).collect();
            if pts.is_empty() {
                return self.number().to_string();
            }
            let i = self.below(pts.len());
            match self.below(4) {
                0 => {
                    pts.remove(i);
                }
                1 => {
                    let p = pts[i].clone();
                    pts.insert(i, p);
                }
                2 => {
                    let p = pts[i].clone();
                    pts.insert(i + 1, format!("{p},{}", self.number()));
                    pts.remove(i);
                }
                _ => {
                    let coords: Vec<&str> = pts[i].split(',').collect();
                    let k = self.below(coords.len());
                    let mut c: Vec<String> = coords.iter().map(|s| s.to_string()).collect();
                    c[k] = self.number().to_string();
                    pts[i] = c.join(",");
                }
            }
            return pts.join(" ");
        }
        if !number_spans(old).is_empty() && self.chance(0.8) {
            return self.number().to_string();
        }
        match self.below(3) {
            0 => self.number().to_string(),
            1 => format!("{old}{old}"),
            _ => self.pick(STRINGS).to_string(),
        }
    }

    // ---- TOML and JSON ----

    /// Mutates a parsed tree: deletes, duplicates or renames a key or array element, replaces
    /// a value by another type or an extreme value, empties an array or table, adds an unknown
    /// key.
    fn tree(&mut self, root: &mut Node, json: bool) {
        let mut paths = Vec::new();
        root.paths(&mut Vec::new(), &mut paths);
        if paths.is_empty() {
            if let Node::Table(t) = root {
                t.push(("x".into(), Node::Int(1)));
                self.note("add key x = 1 to the empty root");
            }
            return;
        }
        let path = paths[self.below(paths.len())].clone();
        let name = root.describe(&path);
        let value = if self.chance(0.3) {
            // Another value of the same document: a name where another name goes, a number
            // of one key in another.
            let src = paths[self.below(paths.len())].clone();
            let mut n = &*root;
            for &i in &src {
                n = match n {
                    Node::Array(a) => &a[i],
                    Node::Table(t) => &t[i].1,
                    _ => break,
                };
            }
            n.clone()
        } else {
            self.value(json)
        };
        let Some((parent, i)) = root.parent_mut(&path) else {
            return;
        };
        let kind = self.below(10);
        match (parent, kind) {
            (Node::Array(a), 0) => {
                a.remove(i);
                self.note(format!("delete {name}"));
            }
            (Node::Array(a), 1) => {
                let c = a[i].clone();
                a.insert(i, c);
                self.note(format!("duplicate {name}"));
            }
            (Node::Array(a), 2) => {
                a.truncate(i);
                self.note(format!("cut the array before {name}"));
            }
            (Node::Table(t), 0) => {
                t.remove(i);
                self.note(format!("delete key {name}"));
            }
            (Node::Table(t), 1) => {
                let (k, v) = t[i].clone();
                // TOML has no duplicate keys: the copy goes in under a near name (an unknown
                // key); JSON writes it twice.
                let k2 = if json { k.clone() } else { format!("{k}_") };
                t.insert(i + 1, (k2, v));
                self.note(format!("duplicate key {name}"));
            }
            (Node::Table(t), 2) => {
                t[i].0.push('x');
                self.note(format!("rename key {name} to {}x", t[i].0));
            }
            (Node::Table(t), 3) => {
                t.push(("unknown_key".into(), Node::Int(1)));
                self.note(format!("add unknown_key beside {name}"));
            }
            (parent, _) => {
                let slot = match parent {
                    Node::Array(a) => &mut a[i],
                    Node::Table(t) => &mut t[i].1,
                    _ => return,
                };
                // Mostly a value of the same kind pushed to an extreme, else another type.
                let new = match (&*slot, self.below(3)) {
                    (Node::Int(_), 0 | 1) => Node::Int(self.pick(&[
                        0,
                        -1,
                        1,
                        i64::MAX,
                        i64::MIN,
                        1 << 32,
                        1 << 53,
                        1 << 60,
                        u32::MAX as i64,
                    ])),
                    (Node::Float(_), 0 | 1) => Node::Float(self.pick(&[
                        f64::NAN,
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                        1e300,
                        -1e300,
                        3.4e38,
                        1e39,
                        -1.0,
                        0.0,
                        -0.0,
                        1e-300,
                    ])),
                    (Node::Str(_), 0) => Node::Str(self.pick(STRINGS).to_string()),
                    (Node::Array(a), 0) if !a.is_empty() => Node::Array(Vec::new()),
                    _ => value,
                };
                self.note(format!("{name} = {new:?}"));
                *slot = new;
            }
        }
    }

    /// A random replacement value of any type.
    fn value(&mut self, json: bool) -> Node {
        match self.below(if json { 10 } else { 9 }) {
            0 => Node::Bool(self.chance(0.5)),
            1 => Node::Int(self.pick(&[0, -1, i64::MAX, i64::MIN, 1 << 40])),
            2 => Node::Float(self.pick(&[f64::NAN, f64::INFINITY, -1e300, 0.5])),
            3 => Node::Str(self.pick(STRINGS).to_string()),
            4 => Node::Array(Vec::new()),
            5 => Node::Array(vec![Node::Int(1), Node::Str("x".into())]),
            6 => Node::Table(Vec::new()),
            7 => Node::Table(vec![("x".into(), Node::Int(1))]),
            8 => Node::Null,
            _ => Node::Raw(
                self.pick(&[
                    "NaN",
                    "Infinity",
                    "1e400",
                    "18446744073709551616",
                    "-0",
                    "1e-400",
                ])
                .to_string(),
            ),
        }
    }

    /// One TOML mutation of `text`: mostly structure-aware on the parsed table (serialised
    /// back), else a text mutation.
    pub fn toml(&mut self, text: &str) -> String {
        if self.chance(0.6) {
            if let Ok(v) = text.parse::<toml::Table>() {
                let mut root = Node::from_toml(&toml::Value::Table(v));
                self.tree(&mut root, false);
                if let Some(toml::Value::Table(t)) = root.to_toml() {
                    if let Ok(s) = toml::to_string(&t) {
                        return s;
                    }
                }
                self.note("(tree could not be written; text mutation instead)");
            }
        }
        self.text(text)
    }

    /// One JSON mutation of `text`: mostly structure-aware on the parsed value, else a text
    /// mutation.
    pub fn json(&mut self, text: &str) -> String {
        if self.chance(0.6) {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(text) {
                let mut root = Node::from_json(&v);
                self.tree(&mut root, true);
                let mut s = String::new();
                root.write_json(&mut s);
                return s;
            }
        }
        self.text(text)
    }
}

impl Mutator {
    /// One JSONL mutation (one JSON value per line): mostly one line mutated as JSON, else a
    /// text mutation (lines deleted, duplicated, swapped, cut).
    pub fn jsonl(&mut self, text: &str) -> String {
        let lines: Vec<&str> = text.lines().collect();
        if lines.is_empty() || self.chance(0.3) {
            return self.text(text);
        }
        let i = self.below(lines.len());
        self.note(format!("line {}:", i + 1));
        let new = self.json(lines[i]).replace('\n', " ");
        let mut out = String::new();
        for (k, l) in lines.iter().enumerate() {
            out.push_str(if k == i { &new } else { l });
            out.push('\n');
        }
        out
    }

    /// One mutation of a safetensors file (an 8-byte little-endian header length, a JSON
    /// header of dtypes, shapes and data offsets, then the data): mostly the header's JSON
    /// mutated structurally (shapes, offsets, dtypes), else the header length replaced, or a
    /// byte-level mutation (in the data a bit flip can make a NaN).
    pub fn safetensors(&mut self, data: &[u8]) -> Vec<u8> {
        let header = (data.len() >= 8)
            .then(|| u64::from_le_bytes(data[..8].try_into().expect("8 bytes")) as usize)
            .filter(|&n| n <= data.len() - 8);
        match (header, self.below(10)) {
            (Some(n), 0..=4) => {
                let json = String::from_utf8_lossy(&data[8..8 + n]).into_owned();
                let new = self.json(&json);
                let mut out = (new.len() as u64).to_le_bytes().to_vec();
                out.extend_from_slice(new.as_bytes());
                out.extend_from_slice(&data[8 + n..]);
                out
            }
            (Some(_), 5) => {
                let w = self.pick(WORDS);
                self.note(format!("header length = {w:#x}"));
                let mut out = data.to_vec();
                out[..8].copy_from_slice(&w.to_le_bytes());
                out
            }
            (Some(n), 6 | 7) if data.len() > 8 + n => {
                // Damage in the data only: the header still parses.
                let at = 8 + n + self.below(data.len() - 8 - n);
                let mut out = data.to_vec();
                if self.chance(0.5) {
                    let bit = self.below(8);
                    out[at] ^= 1 << bit;
                    self.note(format!("flip bit {bit} of data byte {at}"));
                } else {
                    // An f32 NaN / infinity / huge value over four data bytes.
                    let v = self.pick(&[f32::NAN, f32::INFINITY, -3.4e38f32, 1e30]);
                    let at = at.min(data.len().saturating_sub(4));
                    out[at..at + 4].copy_from_slice(&v.to_le_bytes());
                    self.note(format!("f32 {v} at data byte {at}"));
                }
                out
            }
            _ => self.bytes(data),
        }
    }

    /// One mutation of a set of files: a file's content mutated by its kind (`.jsonl`,
    /// `.json`, `.toml`, `.safetensors`, else bytes), or a file deleted, emptied or cut.
    pub fn files(&mut self, files: &Files) -> Files {
        let mut out = files.clone();
        if out.0.is_empty() {
            return out;
        }
        let i = self.below(out.0.len());
        let (name, content) = &mut out.0[i];
        let Some(bytes) = content.as_mut() else {
            return out;
        };
        match self.below(12) {
            0 => {
                self.note(format!("delete {name}"));
                *content = None;
            }
            1 => {
                self.note(format!("empty {name}"));
                bytes.clear();
            }
            2 => {
                let at = self.offset(bytes.len());
                self.note(format!("cut {name} at byte {at}"));
                bytes.truncate(at);
            }
            _ => {
                self.note(format!("in {name}:"));
                let new = if name.ends_with(".jsonl") {
                    self.jsonl(&String::from_utf8_lossy(bytes)).into_bytes()
                } else if name.ends_with(".json") {
                    self.json(&String::from_utf8_lossy(bytes)).into_bytes()
                } else if name.ends_with(".toml") {
                    self.toml(&String::from_utf8_lossy(bytes)).into_bytes()
                } else if name.ends_with(".safetensors") {
                    self.safetensors(bytes)
                } else {
                    self.bytes(bytes)
                };
                *bytes = new;
            }
        }
        out
    }
}

/// [`run`] for a reader of a folder (a checkpoint): each case mutates the `seed` set once or
/// twice ([`Mutator::files`]), writes it into `work`, and runs `check(work, paths)` with the
/// full paths of the set's files (one of which a rejection must name).
pub fn run_on_folder(
    target: &str,
    cases: usize,
    seed: &Files,
    work: ScratchDir,
    check: impl Fn(&std::path::Path, &[String]) -> Result<Verdict, String> + Send + Sync + 'static,
) -> Report {
    let paths: Vec<String> = seed
        .0
        .iter()
        .map(|(name, _)| work.join(name).display().to_string())
        .collect();
    run(
        target,
        cases,
        |m, _| {
            let mut f = m.files(seed);
            for _ in 1..m.count(2) {
                f = m.files(&f);
            }
            f.to_bytes()
        },
        move |input| {
            Files::from_bytes(input)
                .write_to(&work)
                .map_err(|e| e.to_string())?;
            check(&work, &paths)
        },
    )
}

/// A set of files (a checkpoint folder) as one fuzz input: (path relative to the folder,
/// content or `None` for a missing file).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Files(pub Vec<(String, Option<Vec<u8>>)>);

impl Files {
    /// Reads the files `names` of `dir` (a missing one is `None`).
    pub fn read(dir: &std::path::Path, names: &[&str]) -> Self {
        Self(
            names
                .iter()
                .map(|n| (n.to_string(), std::fs::read(dir.join(n)).ok()))
                .collect(),
        )
    }

    /// The set as one byte string (what [`run`] hands to the check, and saves on failure).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        for (name, content) in &self.0 {
            out.extend_from_slice(&(name.len() as u32).to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            match content {
                None => out.push(0),
                Some(c) => {
                    out.push(1);
                    out.extend_from_slice(&(c.len() as u64).to_le_bytes());
                    out.extend_from_slice(c);
                }
            }
        }
        out
    }

    /// The set [`Files::to_bytes`] wrote.
    pub fn from_bytes(mut b: &[u8]) -> Self {
        let mut out = Vec::new();
        let take = |n: usize, b: &mut &[u8]| {
            let (h, t) = b.split_at(n.min(b.len()));
            *b = t;
            h.to_vec()
        };
        while !b.is_empty() {
            let n = u32::from_le_bytes(take(4, &mut b).try_into().unwrap_or([0; 4])) as usize;
            let name = String::from_utf8_lossy(&take(n, &mut b)).into_owned();
            let content = match take(1, &mut b).first() {
                Some(1) => {
                    let n = u64::from_le_bytes(take(8, &mut b).try_into().unwrap_or([0; 8]));
                    Some(take(n as usize, &mut b))
                }
                _ => None,
            };
            out.push((name, content));
        }
        Self(out)
    }

    /// Writes the set into `dir` (creating folders), removing the missing files.
    pub fn write_to(&self, dir: &std::path::Path) -> std::io::Result<()> {
        for (name, content) in &self.0 {
            let path = dir.join(name);
            match content {
                Some(c) => {
                    if let Some(parent) = path.parent() {
                        std::fs::create_dir_all(parent)?;
                    }
                    std::fs::write(&path, c)?;
                }
                None => {
                    let _ = std::fs::remove_file(&path);
                }
            }
        }
        Ok(())
    }
}

/// A scratch folder for `what`, unique to this process and thread, created empty and removed
/// with everything in it when the returned guard is dropped (a test run leaves nothing in the
/// temporary folder; before, every run left some forty folders of checkpoints and data there).
pub fn scratch_dir(what: &str) -> ScratchDir {
    let d = std::env::temp_dir().join(format!(
        "fuzz-{what}-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("a scratch folder");
    ScratchDir(d)
}

/// A folder of [`scratch_dir`]: reads as its path, removed (with its contents) on drop.
#[derive(Debug)]
pub struct ScratchDir(std::path::PathBuf);

impl std::ops::Deref for ScratchDir {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for ScratchDir {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

// ---- Dataset files ------------------------------------------------------------------------

/// Offsets of the length and count fields (and stop-sign flags) of an encoded dataset
/// ([`crate::dataset`], the byte layout of format versions 1 and 2), read from it: where a
/// corrupt value hurts most. `data` must be a well-formed file.
pub fn dataset_fields(data: &[u8]) -> Vec<(usize, &'static str)> {
    let mut out = Vec::new();
    let rd = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes")) as usize;
    let mut p = 12;
    out.push((p, "config length"));
    p += 4 + rd(p);
    out.push((p, "episode count"));
    let episodes = rd(p);
    p += 4;
    for _ in 0..episodes {
        out.push((p, "metadata length"));
        p += 4 + rd(p);
        out.push((p, "route length"));
        p += 4 + 8 * rd(p);
        out.push((p, "state count"));
        let states = rd(p);
        p += 4;
        for _ in 0..states {
            p += 12 + 8 + 12 + 4;
            for what in ["vehicle count", "walker count"] {
                out.push((p, what));
                p += 4 + 20 * rd(p);
            }
            out.push((p, "light count"));
            p += 4 + 17 * rd(p);
            out.push((p, "stop-sign flag"));
            p += 1 + if data[p] == 1 { 32 } else { 0 };
        }
        out.push((p, "step count"));
        p += 4 + 22 * rd(p);
    }
    out
}

/// `body` (a dataset file without its checksum and end marker) with a valid checksum and end
/// marker: what a buggy writer, not disk damage, would leave, so that the parser behind the
/// checksum runs.
pub fn reseal_dataset(body: &[u8]) -> Vec<u8> {
    let mut d = crate::rng::Digest::default();
    d.bytes(body);
    let mut out = body.to_vec();
    out.extend_from_slice(&d.0.to_le_bytes());
    out.extend_from_slice(b"DSEND\0\0\0");
    out
}

/// The first 80 characters of `s` on one line.
pub fn excerpt(s: &str) -> String {
    let one: String = s
        .chars()
        .map(|c| if c == '\n' { ' ' } else { c })
        .take(80)
        .collect();
    if s.chars().count() > 80 {
        format!("{one}…")
    } else {
        one
    }
}

// ---- The harness ---------------------------------------------------------------------------

/// One case: the input bytes and the mutations that made it.
pub struct Case {
    /// The input handed to the reader.
    pub input: Vec<u8>,
    /// What was done to the seed.
    pub log: Vec<String>,
}

/// What a check says about one case.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// The reader accepted the input (and whatever the check then did with it worked).
    Accepted,
    /// The reader refused it with a good error.
    Rejected,
}

/// What [`run`] measured.
#[derive(Clone, Debug)]
pub struct Report {
    /// The target's name.
    pub target: String,
    /// Cases run.
    pub cases: usize,
    /// Cases the reader accepted.
    pub accepted: usize,
    /// Wall time of all cases.
    pub elapsed: Duration,
    /// The slowest case.
    pub slowest: Duration,
    /// The largest single allocation of any case [bytes] (0 without [`TrackingAlloc`]).
    pub largest_allocation: usize,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "fuzz {}: {} cases ({} accepted, {} rejected) in {:.2} s, slowest {:.1} ms, largest allocation {:.1} MB",
            self.target,
            self.cases,
            self.accepted,
            self.cases - self.accepted,
            self.elapsed.as_secs_f64(),
            self.slowest.as_secs_f64() * 1e3,
            self.largest_allocation as f64 / 1e6
        )
    }
}

type Outcome = (
    std::thread::Result<Result<Verdict, String>>,
    Duration,
    usize,
);

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic with a non-string payload".into()
    }
}

/// Runs `cases` cases of `target`: `make(mutator, i)` builds case `i` (drawing from `mutator`,
/// the case's own stream), `check` runs the reader on it and returns whether it accepted or
/// rejected the input, or `Err` with what is wrong (an error that does not name the file, an
/// accepted input that breaks what uses it). Panics with every failure (at most ten are
/// collected) after the run: a panic in `check`, a case slower than [`case_budget`], a larger
/// allocation than [`MAX_CASE_ALLOCATION`], or an `Err`. The failing inputs are written to
/// the temporary folder. `FUZZ_ONLY=i` runs case `i` alone; `FUZZ_VERBOSE=1` prints each case
/// before it runs.
pub fn run(
    target: &str,
    cases: usize,
    mut make: impl FnMut(&mut Mutator, usize) -> Vec<u8>,
    check: impl Fn(&[u8]) -> Result<Verdict, String> + Send + Sync + 'static,
) -> Report {
    let budget = case_budget();
    let only = env_usize("FUZZ_ONLY");
    let verbose = std::env::var("FUZZ_VERBOSE").is_ok_and(|v| v != "0");
    TRACKING.store(true, Ordering::Relaxed);
    let check = Arc::new(check);
    let (to_worker, inbox) = mpsc::channel::<Vec<u8>>();
    let (to_main, results) = mpsc::channel::<Outcome>();
    let worker = {
        let check = check.clone();
        std::thread::Builder::new()
            .name(format!("fuzz-{target}"))
            .spawn(move || {
                TRACKED.with(|t| t.set(true));
                for input in inbox {
                    LARGEST.with(|l| l.set(0));
                    let t0 = Instant::now();
                    let r = catch_unwind(AssertUnwindSafe(|| check(&input)));
                    let dt = t0.elapsed();
                    let big = LARGEST.with(|l| l.get());
                    if to_main.send((r, dt, big)).is_err() {
                        break;
                    }
                }
            })
            .expect("a fuzz worker thread starts")
    };
    let mut report = Report {
        target: target.to_string(),
        cases: 0,
        accepted: 0,
        elapsed: Duration::ZERO,
        slowest: Duration::ZERO,
        largest_allocation: 0,
    };
    let mut failures: Vec<String> = Vec::new();
    let t_all = Instant::now();
    for i in 0..cases {
        if only.is_some_and(|o| o != i) {
            continue;
        }
        let mut m = Mutator::new(target, i as u64);
        let input = make(&mut m, i);
        let case = Case { input, log: m.log };
        if verbose {
            eprintln!("fuzz {target} case {i}: {}", case.log.join("; "));
        }
        to_worker
            .send(case.input.clone())
            .expect("the fuzz worker is alive");
        let fail = |why: String, failures: &mut Vec<String>| {
            let path = std::env::temp_dir().join(format!(
                "fuzz-{}-case{i}.bin",
                target.replace(['/', ' ', ':'], "_")
            ));
            let saved = std::fs::write(&path, &case.input).is_ok();
            failures.push(format!(
                "case {i} [{}]: {why}\n    input{}: {}",
                case.log.join("; "),
                if saved {
                    format!(" (saved to {})", path.display())
                } else {
                    String::new()
                },
                excerpt(&String::from_utf8_lossy(&case.input))
            ));
        };
        // Twice the budget before giving up on the worker: the verdict below still fails a
        // case slower than the budget.
        match results.recv_timeout(budget * 2 + Duration::from_secs(1)) {
            Err(_) => {
                fail(
                    format!("no result after {:?}: the reader hangs", budget * 2),
                    &mut failures,
                );
                // The worker is stuck; report what there is.
                report.cases += 1;
                break;
            }
            Ok((r, dt, big)) => {
                report.cases += 1;
                report.slowest = report.slowest.max(dt);
                report.largest_allocation = report.largest_allocation.max(big);
                match r {
                    Err(p) => fail(format!("panicked: {}", panic_message(&*p)), &mut failures),
                    Ok(Err(why)) => fail(why, &mut failures),
                    Ok(Ok(v)) => {
                        if v == Verdict::Accepted {
                            report.accepted += 1;
                        }
                        if dt > budget {
                            fail(
                                format!(
                                    "took {:.0} ms, over the {budget:?} budget",
                                    dt.as_secs_f64() * 1e3
                                ),
                                &mut failures,
                            );
                        }
                        if big > MAX_CASE_ALLOCATION {
                            fail(
                                format!(
                                    "allocated {big} bytes at once (limit {MAX_CASE_ALLOCATION})"
                                ),
                                &mut failures,
                            );
                        }
                    }
                }
            }
        }
        if failures.len() >= 10 {
            break;
        }
    }
    report.elapsed = t_all.elapsed();
    drop(to_worker);
    if failures.is_empty() {
        worker.join().ok();
    }
    eprintln!("{report}");
    assert!(
        failures.is_empty(),
        "fuzz {target}: {} failing case(s) (rerun one with FUZZ_ONLY=<case>):\n{}",
        failures.len(),
        failures.join("\n")
    );
    report
}

/// Checks that an error message names `file` and one of the `locators` (the element, key or
/// item that is wrong, or a line / byte position); returns the rejection verdict or what is
/// missing. `FUZZ_VERBOSE=2` prints every message checked.
pub fn named_error(msg: &str, file: &str, locators: &[&str]) -> Result<Verdict, String> {
    if std::env::var("FUZZ_VERBOSE").is_ok_and(|v| v == "2") {
        eprintln!("    rejected: {}", msg.replace('\n', " "));
    }
    if !msg.contains(file) {
        return Err(format!("the error does not name the file '{file}': {msg}"));
    }
    if !locators.iter().any(|l| msg.contains(l)) {
        return Err(format!(
            "the error names no element, key or position (one of {locators:?}): {msg}"
        ));
    }
    Ok(Verdict::Rejected)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_case_same_mutations() {
        let seed = "a = 1\nb = [1.5, 2]\n[c]\nd = \"x\"\n";
        let run = |i| {
            let mut m = Mutator::new("t", i);
            let s = m.toml(seed);
            (s, m.log)
        };
        assert_eq!(run(3), run(3));
        let distinct: std::collections::HashSet<String> = (0..50).map(|i| run(i).0).collect();
        assert!(distinct.len() > 20, "{}", distinct.len());
    }

    #[test]
    fn numbers_are_found() {
        let t = "x=\"1.5,-2e3 7\" id=a1 v=+0.5";
        let s: Vec<&str> = number_spans(t).into_iter().map(|r| &t[r]).collect();
        assert_eq!(s, vec!["1.5", "-2e3", "7", "+0.5"]);
    }

    #[global_allocator]
    static ALLOC: TrackingAlloc = TrackingAlloc;

    #[test]
    #[should_panic(expected = "panicked: boom")]
    fn a_panicking_reader_fails_the_run() {
        run("self-panic", 3, |_, _| vec![1], |_| panic!("boom"));
    }

    #[test]
    #[should_panic(expected = "allocated")]
    fn a_huge_allocation_fails_the_run() {
        run(
            "self-alloc",
            1,
            |_, _| vec![1],
            |_| {
                let v = vec![0u8; MAX_CASE_ALLOCATION + 1];
                Ok(if v.len() > 1 {
                    Verdict::Accepted
                } else {
                    Verdict::Rejected
                })
            },
        );
    }

    #[test]
    fn a_good_reader_passes_and_files_round_trip() {
        let r = run(
            "self-ok",
            20,
            |m, _| m.bytes(b"hello"),
            |b| {
                Ok(if b.is_empty() {
                    Verdict::Rejected
                } else {
                    Verdict::Accepted
                })
            },
        );
        assert_eq!(r.cases, 20);
        let f = Files(vec![
            ("a.json".into(), Some(b"{}".to_vec())),
            ("b".into(), None),
        ]);
        assert_eq!(Files::from_bytes(&f.to_bytes()), f);
    }

    #[test]
    fn xml_map_ranges() {
        let x = r#"<net><a k="1"/><b><c/></b></net>"#;
        let m = XmlMap::new(x);
        let els: Vec<&str> = m.elements.iter().map(|r| &x[r.clone()]).collect();
        assert_eq!(els, vec![r#"<a k="1"/>"#, "<b><c/></b>", "<c/>"]);
        assert_eq!(&x[m.attributes[0].1.clone()], "1");
    }
}
