//! Fuzzing the configuration loader: generated scenario files, most of them valid TOML with
//! mutated keys and values (any type, NaN, infinities, huge and negative numbers, unknown and
//! misspelt keys, removed keys), some with the text itself mangled. The loader must never panic;
//! every rejection must name the key it is about; every acceptance must write back to TOML and
//! load to the same scenario.
//!
//! 10,000 cases by default (a few seconds in CI); `WMR_FUZZ_CASES=1000000 cargo test --release
//! --test config_fuzz` runs the longer campaign.

use proptest::prelude::*;
use wmr_rt::config::{ConfigError, Scenario};

/// Every leaf of the paper scenario written out: `(path, value)`.
fn leaves() -> Vec<(Vec<String>, toml::Value)> {
    fn walk(prefix: &[String], table: &toml::Table, out: &mut Vec<(Vec<String>, toml::Value)>) {
        for (key, value) in table {
            let mut path = prefix.to_vec();
            path.push(key.clone());
            match value {
                toml::Value::Table(t) => walk(&path, t, out),
                other => out.push((path, other.clone())),
            }
        }
    }
    let mut out = Vec::new();
    walk(&[], &base_table(), &mut out);
    out
}

fn base_table() -> toml::Table {
    let text = Scenario::default_scenario()
        .unwrap()
        .to_toml_string()
        .unwrap();
    text.parse().unwrap()
}

/// Any TOML value, weighted towards the troublesome ones.
fn any_value() -> impl Strategy<Value = toml::Value> {
    let leaf = prop_oneof![
        2 => any::<i64>().prop_map(toml::Value::Integer),
        6 => prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(-0.0),
            Just(0.0),
            Just(1e300),
            Just(-1e-300),
            -1e6..1e6f64,
            any::<f64>(),
        ]
        .prop_map(toml::Value::Float),
        1 => any::<bool>().prop_map(toml::Value::Boolean),
        1 => "[a-z_]{0,12}".prop_map(toml::Value::String),
        2 => (0i64..200).prop_map(toml::Value::Integer),
    ];
    leaf.prop_recursive(2, 8, 4, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(toml::Value::Array),
            prop::collection::btree_map("[a-z_]{1,8}", inner, 0..3)
                .prop_map(|m| toml::Value::Table(m.into_iter().collect())),
        ]
    })
}

/// One change to the document.
#[derive(Debug, Clone)]
enum Mutation {
    /// Replace leaf `index` with a value.
    Set(usize, toml::Value),
    /// Remove leaf `index`.
    Remove(usize),
    /// Add key `name` beside leaf `index`.
    Add(usize, String, toml::Value),
    /// Rename leaf `index` to `name`.
    Rename(usize, String),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (any::<prop::sample::Index>(), any_value()).prop_map(|(i, v)| Mutation::Set(i.index(usize::MAX), v)),
        1 => any::<prop::sample::Index>().prop_map(|i| Mutation::Remove(i.index(usize::MAX))),
        1 => (any::<prop::sample::Index>(), "[a-z_]{1,10}", any_value()).prop_map(|(i, k, v)| Mutation::Add(i.index(usize::MAX), k, v)),
        1 => (any::<prop::sample::Index>(), "[a-z_]{1,10}").prop_map(|(i, k)| Mutation::Rename(i.index(usize::MAX), k)),
    ]
}

fn table_at<'a>(root: &'a mut toml::Table, path: &[String]) -> Option<&'a mut toml::Table> {
    let mut table = root;
    for key in path {
        table = table.get_mut(key)?.as_table_mut()?;
    }
    Some(table)
}

/// Applies the mutations; returns the document and the key names they touched.
fn mutate(mutations: &[Mutation]) -> (toml::Table, Vec<String>) {
    let leaves = leaves();
    let mut root = base_table();
    let mut touched = Vec::new();
    for m in mutations {
        let index = match m {
            Mutation::Set(i, _)
            | Mutation::Remove(i)
            | Mutation::Add(i, ..)
            | Mutation::Rename(i, _) => i % leaves.len(),
        };
        let (path, _) = &leaves[index];
        let (parent, key) = path.split_at(path.len() - 1);
        let Some(table) = table_at(&mut root, parent) else {
            continue;
        };
        touched.extend(path.iter().cloned());
        match m {
            Mutation::Set(_, v) => {
                table.insert(key[0].clone(), v.clone());
            }
            Mutation::Remove(_) => {
                table.remove(&key[0]);
            }
            Mutation::Add(_, name, v) => {
                table.insert(name.clone(), v.clone());
                touched.push(name.clone());
            }
            Mutation::Rename(_, name) => {
                if let Some(v) = table.remove(&key[0]) {
                    table.insert(name.clone(), v);
                    touched.push(name.clone());
                }
            }
        }
    }
    (root, touched)
}

fn cases() -> u32 {
    std::env::var("WMR_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000)
}

/// What every outcome must satisfy; `touched` are the key names the mutations changed (empty for
/// mangled text).
fn check(text: &str, touched: &[String]) -> Result<(), TestCaseError> {
    match Scenario::from_toml_str(text, "fuzz.toml") {
        Ok(scenario) => {
            let back = scenario.to_toml_string().map_err(|e| {
                TestCaseError::fail(format!("accepted but not writable: {e}\n{text}"))
            })?;
            let again = Scenario::from_toml_str(&back, "written")
                .map_err(|e| TestCaseError::fail(format!("written back, refused: {e}\n{back}")))?;
            prop_assert_eq!(again, scenario);
        }
        Err(error) => {
            let message = error.to_string();
            match &error {
                ConfigError::Parse { key, .. } => {
                    prop_assert!(!key.is_empty(), "{}", message);
                    prop_assert!(message.contains("key `"), "{}", message);
                    if !touched.is_empty() && key.as_str() != "(top level)" {
                        // A structural error is about a key the mutations changed, or its table.
                        prop_assert!(
                            touched.iter().any(|t| key.split('.').any(|part| part == t)),
                            "`{}` names no touched key {:?}",
                            message,
                            touched
                        );
                    } else if !touched.is_empty() {
                        // Root level: the message names the key.
                        prop_assert!(
                            touched.iter().any(|t| message.contains(t.as_str())),
                            "`{}` names no touched key {:?}",
                            message,
                            touched
                        );
                    }
                }
                ConfigError::Invalid { key, .. } => {
                    let last = key.rsplit('.').next().unwrap_or(key);
                    // A rule between keys names the other key in what it expects.
                    prop_assert!(
                        text.contains(last)
                            || touched
                                .iter()
                                .any(|t| t == last || message.contains(t.as_str())),
                        "{}",
                        message
                    );
                    prop_assert!(message.contains("expected"), "{}", message);
                }
                ConfigError::Syntax { line, column, .. } => {
                    prop_assert!(*line >= 1 && *column >= 1, "{}", message);
                    prop_assert!(
                        message.starts_with(&format!("fuzz.toml:{line}:{column}: ")),
                        "{}",
                        message
                    );
                    prop_assert!(!message.contains('\n'), "{}", message);
                }
                other => prop_assert!(false, "unexpected error kind {:?}", other),
            }
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn mutated_scenarios_never_panic_and_every_rejection_names_its_key(
        mutations in prop::collection::vec(mutation(), 1..4),
        mangle in prop::option::weighted(0.15, (any::<prop::sample::Index>(), "[\\[\\]=\"'.#a-z0-9 \\n]{1,6}")),
    ) {
        let (table, touched) = mutate(&mutations);
        let text = toml::to_string(&table).unwrap_or_default();
        match mangle {
            None => check(&text, &touched)?,
            Some((at, junk)) => {
                let mut cut = at.index(text.len().max(1));
                while !text.is_char_boundary(cut) {
                    cut -= 1;
                }
                let mangled = format!("{}{}{}", &text[..cut], junk, &text[cut..]);
                check(&mangled, &[])?;
            }
        }
    }
}
