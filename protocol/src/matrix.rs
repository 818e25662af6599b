//! Stage matrices: one stage of a spec written once for several seeds and settings, in the
//! spirit of a CI matrix or Hydra's multirun.
//!
//! ```toml
//! [[stages]]
//! name = "{r.tag}-s{seed}"
//! kind = "train"
//! inputs = ["dataset"]
//! params = { variant = "{r.variant}", seed = "{seed}" }
//! matrix = { seed = [1, 2], r = [{ tag = "gen2act", variant = "gen2act" }, { tag = "rt1", variant = "rt1", params = { steps = 6000 } }] }
//! ```
//!
//! is the four stages `gen2act-s1`, `gen2act-s2`, `rt1-s1` and `rt1-s2`. The rules:
//!
//! - `matrix` is a table of axes, each a non-empty array of values, and the stage becomes one
//!   stage for each combination of one value an axis (axes in the order of their names, the
//!   last varying fastest); or an array of such tables, the stages of each in turn.
//! - Every string of the stage (its name, inputs, parameters...) may name an axis, `{seed}`,
//!   or a field of an axis whose values are tables, `{r.tag}`. A string that is one
//!   placeholder and nothing else takes the value itself, of its type (`seed = "{seed}"` is an
//!   integer, `inputs = "{run.inputs}"` a list); elsewhere the value is written into the text.
//!   `{{` and `}}` are braces. A stage without a matrix is taken as written.
//! - A table value's `params` are added to the stage's parameters (a parameter set by both
//!   is an error).
//!
//! Expansion happens on the spanned document, so an error in an expanded stage points at the
//! line of its template.

use std::ops::Range;

use toml::Spanned;
use toml::de::{DeArray, DeTable, DeValue};

/// An error of expansion, with where it is.
pub struct MatrixError {
    /// What is wrong and how to fix it.
    pub message: String,
    /// Where in the text.
    pub span: Range<usize>,
}

fn err<T>(span: Range<usize>, message: String) -> Result<T, MatrixError> {
    Err(MatrixError { message, span })
}

/// The document with every stage that has a `matrix` replaced by its expansions.
pub fn expand(mut doc: Spanned<DeTable<'_>>) -> Result<Spanned<DeTable<'_>>, MatrixError> {
    let Some(stages) = doc.get_mut().get_mut("stages") else { return Ok(doc) };
    let span = stages.span();
    let DeValue::Array(list) = stages.get_ref() else { return Ok(doc) };
    let mut out = DeArray::new();
    for stage in list.iter() {
        match stage.get_ref() {
            DeValue::Table(t) if t.contains_key("matrix") => {
                for expanded in expand_stage(t, stage.span())? {
                    out.push(expanded);
                }
            }
            _ => out.push(stage.clone()),
        }
    }
    *stages = Spanned::new(span, DeValue::Array(out));
    Ok(doc)
}

/// One combination: each axis's name and its value.
type Combination<'a, 'i> = Vec<(&'a str, &'a Spanned<DeValue<'i>>)>;

fn expand_stage<'i>(template: &DeTable<'i>, span: Range<usize>) -> Result<Vec<Spanned<DeValue<'i>>>, MatrixError> {
    let matrix = template.get("matrix").expect("a matrix stage");
    let products: Vec<&DeTable<'i>> = match matrix.get_ref() {
        DeValue::Table(t) => vec![t],
        DeValue::Array(a) => {
            a.iter().map(|p| p.get_ref().as_table().ok_or_else(|| not_axes(p.span()))).collect::<Result<_, _>>()?
        }
        _ => return Err(not_axes(matrix.span())),
    };
    let mut stages = Vec::new();
    for product in products {
        for combination in combinations(product, matrix.span())? {
            stages.push(Spanned::new(span.clone(), DeValue::Table(instantiate(template, &combination)?)));
        }
    }
    Ok(stages)
}

fn not_axes(span: Range<usize>) -> MatrixError {
    MatrixError {
        message: "`matrix` must be a table of axes (`seed = [1, 2]`) or an array of such tables".into(),
        span,
    }
}

/// Every combination of one value an axis, the last axis varying fastest.
fn combinations<'a, 'i>(product: &'a DeTable<'i>, span: Range<usize>) -> Result<Vec<Combination<'a, 'i>>, MatrixError> {
    if product.is_empty() {
        return err(span, "a `matrix` has no axes; give at least one, `seed = [1, 2]`".into());
    }
    let mut all: Vec<Combination<'a, 'i>> = vec![Vec::new()];
    for (name, values) in product.iter() {
        let Some(values) = values.get_ref().as_array().filter(|a| !a.is_empty()) else {
            return err(values.span(), format!("matrix axis `{}` must be a non-empty array of values", name.get_ref()));
        };
        all = all
            .into_iter()
            .flat_map(|c| {
                values.iter().map(move |v| {
                    let mut c = c.clone();
                    c.push((name.get_ref().as_ref(), v));
                    c
                })
            })
            .collect();
    }
    Ok(all)
}

/// The template with its placeholders filled in from `c` and its table values' `params` added.
fn instantiate<'i>(template: &DeTable<'i>, c: &Combination<'_, 'i>) -> Result<DeTable<'i>, MatrixError> {
    let mut stage = DeTable::new();
    for (key, value) in template.iter().filter(|(k, _)| k.get_ref() != "matrix") {
        stage.insert(key.clone(), fill(value, c)?);
    }
    for (_, value) in c {
        let Some(extra) = value.get_ref().as_table().and_then(|t| t.get("params")) else { continue };
        let Some(extra_table) = extra.get_ref().as_table() else {
            return err(extra.span(), "a matrix value's `params` must be a table of parameters".into());
        };
        let params_key = Spanned::new(extra.span(), "params".into());
        let params =
            stage.entry(params_key).or_insert_with(|| Spanned::new(extra.span(), DeValue::Table(DeTable::new())));
        let span = params.span();
        let DeValue::Table(params) = params.get_mut() else {
            return err(span, "`params` must be a table".into());
        };
        for (k, v) in extra_table.iter() {
            if params.contains_key(k.get_ref().as_ref()) {
                return err(
                    k.span(),
                    format!("parameter `{}` is set by the stage and by its matrix value; set it in one", k.get_ref()),
                );
            }
            params.insert(k.clone(), fill(v, c)?);
        }
    }
    Ok(stage)
}

/// A value with every string's placeholders filled in.
fn fill<'i>(value: &Spanned<DeValue<'i>>, c: &Combination<'_, 'i>) -> Result<Spanned<DeValue<'i>>, MatrixError> {
    let span = value.span();
    Ok(match value.get_ref() {
        DeValue::String(s) => fill_str(s, span, c)?,
        DeValue::Array(a) => {
            let mut out = DeArray::new();
            for v in a.iter() {
                out.push(fill(v, c)?);
            }
            Spanned::new(span, DeValue::Array(out))
        }
        DeValue::Table(t) => {
            let mut out = DeTable::new();
            for (k, v) in t.iter() {
                out.insert(k.clone(), fill(v, c)?);
            }
            Spanned::new(span, DeValue::Table(out))
        }
        _ => value.clone(),
    })
}

fn fill_str<'i>(s: &str, span: Range<usize>, c: &Combination<'_, 'i>) -> Result<Spanned<DeValue<'i>>, MatrixError> {
    // One placeholder and nothing else: the value itself.
    if let Some(name) = s.strip_prefix('{').and_then(|r| r.strip_suffix('}'))
        && !name.is_empty()
        && !name.contains(['{', '}'])
    {
        return Ok(Spanned::new(span.clone(), lookup(name, &span, c)?.get_ref().clone()));
    }
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find(['{', '}']) {
        out.push_str(&rest[..i]);
        let after = &rest[i + 1..];
        match (rest.as_bytes()[i], after.as_bytes().first()) {
            (b'{', Some(b'{')) | (b'}', Some(b'}')) => {
                out.push(rest.as_bytes()[i] as char);
                rest = &after[1..];
            }
            (b'{', _) => {
                let Some(end) = after.find('}') else {
                    return err(span, format!("`{s}` has a `{{` without its `}}`; write `{{{{` for a brace"));
                };
                out.push_str(&text(&after[..end], &span, c)?);
                rest = &after[end + 1..];
            }
            _ => return err(span, format!("`{s}` has a `}}` without its `{{`; write `}}}}` for a brace")),
        }
    }
    out.push_str(rest);
    Ok(Spanned::new(span, DeValue::String(out.into())))
}

/// The value a placeholder names: an axis, or a field of an axis's table value.
fn lookup<'a, 'i>(
    name: &str,
    span: &Range<usize>,
    c: &'a Combination<'_, 'i>,
) -> Result<&'a Spanned<DeValue<'i>>, MatrixError> {
    let (axis, field) = match name.split_once('.') {
        Some((a, f)) => (a, Some(f)),
        None => (name, None),
    };
    let Some((_, value)) = c.iter().find(|(a, _)| *a == axis) else {
        let axes: Vec<&str> = c.iter().map(|(a, _)| *a).collect();
        return err(
            span.clone(),
            format!("`{{{name}}}` names no axis of the stage's matrix; its axes are {}", axes.join(", ")),
        );
    };
    let Some(field) = field else { return Ok(value) };
    value.get_ref().as_table().and_then(|t| t.get(field)).ok_or_else(|| MatrixError {
        message: format!("`{{{name}}}`: this value of axis `{axis}` has no field `{field}`"),
        span: span.clone(),
    })
}

/// A placeholder's value written into a string.
fn text(name: &str, span: &Range<usize>, c: &Combination<'_, '_>) -> Result<String, MatrixError> {
    match lookup(name, span, c)?.get_ref() {
        DeValue::String(s) => Ok(s.to_string()),
        DeValue::Integer(i) => Ok(i.as_str().to_string()),
        DeValue::Float(f) => Ok(f.as_str().to_string()),
        DeValue::Boolean(b) => Ok(b.to_string()),
        other => err(
            span.clone(),
            format!("`{{{name}}}` is {}; only a string that is the placeholder alone can take it", other.type_str()),
        ),
    }
}

#[cfg(test)]
mod tests {
    use crate::PipelineSpec;

    fn parse(stages: &str) -> Result<PipelineSpec, String> {
        PipelineSpec::parse(&format!("name = \"p\"\n{stages}"), "p.toml").map_err(|e| e.to_string())
    }

    #[test]
    fn a_matrix_stage_is_one_stage_a_combination_with_its_values_in_place() {
        let spec = parse(
            r#"[[stages]]
name = "data"
kind = "echo"
[[stages]]
name = "{r.tag}-s{seed}"
kind = "sleep"
inputs = ["data"]
params = { ms = "{seed}" }
[[stages.matrix]]
seed = [1, 2]
r = [{ tag = "a" }, { tag = "b", params = { quick = { ms = 1 } } }]
[[stages.matrix]]
seed = [7]
r = [{ tag = "c{x}" }]
[[stages]]
name = "all"
kind = "echo"
inputs = "{i}"
params = { salt = 3 }
matrix = { i = [["a-s1", "b-s2"]] }
"#,
        )
        .expect("spec");
        let names: Vec<&str> = spec.stages.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["data", "a-s1", "a-s2", "b-s1", "b-s2", "c{x}-s7", "all"], "axes by name, the last fastest");
        let b2 = spec.stage("b-s2").expect("b-s2");
        assert_eq!(b2.params.get("ms"), Some(&toml::Value::Integer(2)), "a whole placeholder keeps the value's type");
        assert!(b2.params.get("quick").is_some(), "a table value's params are added");
        assert!(spec.stage("a-s1").expect("a-s1").params.get("quick").is_none());
        assert_eq!(spec.stage("all").expect("all").inputs, ["a-s1", "b-s2"]);
        // A value is put in as it is: its own braces are not placeholders.
        assert!(spec.stage("c{x}-s7").is_some());
    }

    #[test]
    fn a_bad_matrix_is_named_where_it_is() {
        let stage = |name: &str, matrix: &str| {
            parse(&format!(
                "[[stages]]\nname = \"{name}\"\nkind = \"sleep\"\nparams = {{ ms = 1 }}\nmatrix = {matrix}\n"
            ))
            .expect_err("refused")
        };
        let e = stage("s{seeed}", "{ seed = [1] }");
        assert!(e.starts_with("p.toml:3:8: `{seeed}` names no axis of the stage's matrix; its axes are seed"), "{e}");
        let e = stage("s{r.tag}", "{ r = [{ name = \"a\" }] }");
        assert!(e.contains("`{r.tag}`: this value of axis `r` has no field `tag`"), "{e}");
        let e = stage("s{r}", "{ r = [{ name = \"a\" }] }");
        assert!(e.contains("`{r}` is table; only a string that is the placeholder alone can take it"), "{e}");
        assert!(stage("s{seed", "{ seed = [1] }").contains("has a `{` without its `}`"));
        let e = stage("s{seed}", "{ seed = [] }");
        assert!(e.starts_with("p.toml:6:19: matrix axis `seed` must be a non-empty array"), "{e}");
        assert!(stage("s{seed}", "{}").contains("a `matrix` has no axes"));
        assert!(stage("s{seed}", "3").contains("`matrix` must be a table of axes"));
        let e = stage("s{r.n}", "{ r = [{ n = \"a\", params = { ms = 2 } }] }");
        assert!(e.contains("parameter `ms` is set by the stage and by its matrix value; set it in one"), "{e}");
        // Two combinations with one name are two stages of one name.
        assert!(stage("s", "{ seed = [1, 2] }").contains("stage `s` is defined twice"));
        // An expanded stage's parameters are checked as any stage's, at the template's line.
        let e = parse("[[stages]]\nname = \"s{seed}\"\nkind = \"sleep\"\nparams = { ms = \"{seed}\" }\nmatrix = { seed = [1, \"x\"] }\n")
            .expect_err("a string for ms");
        assert!(e.contains("stage `sx` (sleep): invalid type: string \"x\", expected u64"), "{e}");
    }
}
