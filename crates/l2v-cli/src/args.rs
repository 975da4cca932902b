//! A small command-line parser: `--flag value`, `--switch`, positionals. Each subcommand
//! says which flags it takes, so a misspelt flag is an error, not silently ignored.

use std::collections::HashMap;

pub struct Args {
    pub positional: Vec<String>,
    values: HashMap<&'static str, Vec<String>>,
    switches: Vec<&'static str>,
}

/// A flag a subcommand takes: its name and how many values follow it (0 for a switch).
pub type Spec = (&'static str, usize);

pub fn parse(argv: impl IntoIterator<Item = String>, spec: &[Spec]) -> Result<Args, String> {
    let mut a = Args { positional: Vec::new(), values: HashMap::new(), switches: Vec::new() };
    let mut it = argv.into_iter();
    while let Some(arg) = it.next() {
        if arg == "-h" || arg == "--help" {
            return Err(String::new());
        }
        if !arg.starts_with("--") {
            a.positional.push(arg);
            continue;
        }
        let (name, inline) = match arg.split_once('=') {
            Some((n, v)) => (n.to_string(), Some(v.to_string())),
            None => (arg.clone(), None),
        };
        let &(flag, n) = spec.iter().find(|(f, _)| *f == name).ok_or_else(|| format!("unknown argument {name}"))?;
        if n == 0 {
            a.switches.push(flag);
            continue;
        }
        let vals = a.values.entry(flag).or_default();
        if let Some(v) = inline {
            vals.push(v);
        }
        while !vals.len().is_multiple_of(n) || vals.is_empty() {
            vals.push(it.next().ok_or_else(|| format!("{flag} needs {n} value{}", if n > 1 { "s" } else { "" }))?);
        }
    }
    Ok(a)
}

impl Args {
    pub fn has(&self, flag: &str) -> bool {
        self.switches.contains(&flag)
    }
    /// The last value given for a flag (a later flag overrides an earlier one).
    pub fn get(&self, flag: &str) -> Option<&str> {
        self.values.get(flag).and_then(|v| v.last()).map(String::as_str)
    }
    /// Every value given for a repeatable flag.
    pub fn all(&self, flag: &str) -> Vec<String> {
        self.values.get(flag).cloned().unwrap_or_default()
    }
    pub fn require(&self, flag: &str) -> Result<&str, String> {
        self.get(flag).ok_or_else(|| format!("{flag} is required"))
    }
    pub fn num<T: std::str::FromStr>(&self, flag: &str, default: T) -> Result<T, String> {
        match self.get(flag) {
            Some(v) => v.parse().map_err(|_| format!("{flag} needs a number, got \"{v}\"")),
            None => Ok(default),
        }
    }
}
