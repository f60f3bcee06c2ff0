//! The small arithmetic language used wherever a rule needs a frame or a number:
//! `grab + 10`, `max(grab + 11, n - 45)`, `closes[k]`, `coalesce(scoop, grab)`, `last(cycles.pour)`.
//!
//! Values are `Option<f64>`: a reference to an event that was not found is `None`, and `None`
//! propagates through arithmetic and `min`/`max`; `coalesce` picks the first present value.

use std::fmt;

/// A number or an expression such as `grab + 10`, as written in a rule file.
#[derive(Debug, Clone, serde::Deserialize, PartialEq)]
#[serde(untagged)]
pub enum ExprSrc {
    Num(f64),
    Text(String),
}

impl ExprSrc {
    pub fn text(&self) -> String {
        match self {
            ExprSrc::Num(v) => v.to_string(),
            ExprSrc::Text(s) => s.clone(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinOp {
    Add,
    Sub,
    Mul,
    Div,
}

/// Parsed expression with names still as text.
#[derive(Debug, Clone, PartialEq)]
pub enum Ast {
    Num(f64),
    Name(String),
    Index(String, Box<Ast>),
    Call(String, Vec<Ast>),
    Bin(BinOp, Box<Ast>, Box<Ast>),
    Neg(Box<Ast>),
}

/// Functions the language knows, with their arity (None = one or more).
pub const FUNCTIONS: &[(&str, Option<usize>)] = &[
    ("min", None),
    ("max", None),
    ("clamp", Some(3)),
    ("coalesce", None),
    ("abs", Some(1)),
    ("floor", Some(1)),
    ("round", Some(1)),
    ("first", Some(1)),
    ("last", Some(1)),
    ("len", Some(1)),
];

/// Functions whose single argument is a list.
pub fn takes_list(f: &str) -> bool {
    matches!(f, "first" | "last" | "len")
}

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Num(f64),
    Ident(String),
    Sym(char),
}

fn lex(s: &str) -> Result<Vec<Tok>, String> {
    let cs: Vec<char> = s.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < cs.len() {
        let c = cs[i];
        if c.is_whitespace() {
            i += 1;
        } else if c.is_ascii_digit()
            || (c == '.' && cs.get(i + 1).is_some_and(|d| d.is_ascii_digit()))
        {
            let st = i;
            while i < cs.len()
                && (cs[i].is_ascii_digit()
                    || cs[i] == '.'
                    || cs[i] == 'e'
                    || ((cs[i] == '-' || cs[i] == '+') && cs[i - 1] == 'e'))
            {
                i += 1;
            }
            let t: String = cs[st..i].iter().collect();
            out.push(Tok::Num(
                t.parse().map_err(|_| format!("bad number `{t}`"))?,
            ));
        } else if c.is_ascii_alphabetic() || c == '_' {
            let st = i;
            while i < cs.len() && (cs[i].is_ascii_alphanumeric() || cs[i] == '_' || cs[i] == '.') {
                i += 1;
            }
            out.push(Tok::Ident(cs[st..i].iter().collect()));
        } else if "+-*/()[],".contains(c) {
            out.push(Tok::Sym(c));
            i += 1;
        } else {
            return Err(format!("unexpected character `{c}`"));
        }
    }
    Ok(out)
}

struct Parser {
    t: Vec<Tok>,
    p: usize,
}

impl Parser {
    fn peek(&self) -> Option<&Tok> {
        self.t.get(self.p)
    }
    fn eat(&mut self, c: char) -> bool {
        if self.peek() == Some(&Tok::Sym(c)) {
            self.p += 1;
            true
        } else {
            false
        }
    }
    fn expect(&mut self, c: char) -> Result<(), String> {
        if self.eat(c) {
            Ok(())
        } else {
            Err(format!("expected `{c}`"))
        }
    }
    fn sum(&mut self) -> Result<Ast, String> {
        let mut l = self.term()?;
        loop {
            let op = if self.eat('+') {
                BinOp::Add
            } else if self.eat('-') {
                BinOp::Sub
            } else {
                return Ok(l);
            };
            l = Ast::Bin(op, Box::new(l), Box::new(self.term()?));
        }
    }
    fn term(&mut self) -> Result<Ast, String> {
        let mut l = self.unary()?;
        loop {
            let op = if self.eat('*') {
                BinOp::Mul
            } else if self.eat('/') {
                BinOp::Div
            } else {
                return Ok(l);
            };
            l = Ast::Bin(op, Box::new(l), Box::new(self.unary()?));
        }
    }
    fn unary(&mut self) -> Result<Ast, String> {
        if self.eat('-') {
            return Ok(Ast::Neg(Box::new(self.unary()?)));
        }
        self.atom()
    }
    fn atom(&mut self) -> Result<Ast, String> {
        match self.peek().cloned() {
            Some(Tok::Num(v)) => {
                self.p += 1;
                Ok(Ast::Num(v))
            }
            Some(Tok::Ident(name)) => {
                self.p += 1;
                if self.eat('(') {
                    let mut args = Vec::new();
                    if !self.eat(')') {
                        loop {
                            args.push(self.sum()?);
                            if self.eat(')') {
                                break;
                            }
                            self.expect(',')?;
                        }
                    }
                    let Some((_, arity)) = FUNCTIONS.iter().find(|(f, _)| *f == name) else {
                        let known: Vec<_> = FUNCTIONS.iter().map(|(f, _)| *f).collect();
                        return Err(format!(
                            "unknown function `{name}` (known: {})",
                            known.join(", ")
                        ));
                    };
                    match arity {
                        Some(a) if args.len() != *a => {
                            return Err(format!(
                                "`{name}` takes {a} argument(s), got {}",
                                args.len()
                            ))
                        }
                        None if args.is_empty() => {
                            return Err(format!("`{name}` needs at least one argument"))
                        }
                        _ => {}
                    }
                    Ok(Ast::Call(name, args))
                } else if self.eat('[') {
                    let i = self.sum()?;
                    self.expect(']')?;
                    Ok(Ast::Index(name, Box::new(i)))
                } else {
                    Ok(Ast::Name(name))
                }
            }
            Some(Tok::Sym('(')) => {
                self.p += 1;
                let e = self.sum()?;
                self.expect(')')?;
                Ok(e)
            }
            Some(t) => Err(format!("unexpected `{}`", tok_text(&t))),
            None => Err("unexpected end of expression".into()),
        }
    }
}

fn tok_text(t: &Tok) -> String {
    match t {
        Tok::Num(v) => v.to_string(),
        Tok::Ident(s) => s.clone(),
        Tok::Sym(c) => c.to_string(),
    }
}

/// Parse an expression; the error says what was expected.
pub fn parse(src: &str) -> Result<Ast, String> {
    let mut p = Parser { t: lex(src)?, p: 0 };
    let e = p.sum()?;
    if let Some(t) = p.peek() {
        return Err(format!("unexpected `{}` after the expression", tok_text(t)));
    }
    Ok(e)
}

/// Every name the expression refers to (list names included), for dependency tracking.
pub fn names(a: &Ast, out: &mut Vec<String>) {
    match a {
        Ast::Num(_) => {}
        Ast::Name(n) => out.push(n.clone()),
        Ast::Index(n, i) => {
            out.push(n.clone());
            names(i, out);
        }
        Ast::Call(_, args) => args.iter().for_each(|x| names(x, out)),
        Ast::Bin(_, l, r) => {
            names(l, out);
            names(r, out);
        }
        Ast::Neg(x) => names(x, out),
    }
}

/// What evaluation needs from its surroundings.
pub trait Scope {
    fn value(&self, name: &str) -> Option<f64>;
    /// A list (of frames); `None` entries are missing occurrences.
    fn list(&self, name: &str) -> Vec<Option<f64>>;
}

/// Evaluate a checked expression.
pub fn eval(a: &Ast, s: &dyn Scope) -> Option<f64> {
    match a {
        Ast::Num(v) => Some(*v),
        Ast::Name(n) => s.value(n),
        Ast::Index(n, i) => {
            let i = eval(i, s)?;
            if i < 0.0 || i.fract() != 0.0 {
                return None;
            }
            s.list(n).get(i as usize).copied().flatten()
        }
        Ast::Neg(x) => eval(x, s).map(|v| -v),
        Ast::Bin(op, l, r) => {
            let (l, r) = (eval(l, s)?, eval(r, s)?);
            Some(match op {
                BinOp::Add => l + r,
                BinOp::Sub => l - r,
                BinOp::Mul => l * r,
                BinOp::Div => l / r,
            })
        }
        Ast::Call(f, args) => {
            if takes_list(f) {
                let Ast::Name(n) = &args[0] else { return None };
                let l = s.list(n);
                return match f.as_str() {
                    "first" => l.iter().flatten().next().copied(),
                    "last" => l.iter().rev().flatten().next().copied(),
                    _ => Some(l.iter().flatten().count() as f64),
                };
            }
            if f == "coalesce" {
                return args.iter().find_map(|x| eval(x, s));
            }
            let vs: Option<Vec<f64>> = args.iter().map(|x| eval(x, s)).collect();
            let vs = vs?;
            match f.as_str() {
                "min" => vs.into_iter().reduce(f64::min),
                "max" => vs.into_iter().reduce(f64::max),
                "clamp" => Some(vs[0].max(vs[1]).min(vs[2])),
                "abs" => Some(vs[0].abs()),
                "floor" => Some(vs[0].floor()),
                "round" => Some(vs[0].round()),
                _ => None,
            }
        }
    }
}

impl fmt::Display for Ast {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Ast::Num(v) => write!(f, "{v}"),
            Ast::Name(n) => write!(f, "{n}"),
            Ast::Index(n, i) => write!(f, "{n}[{i}]"),
            Ast::Call(n, a) => {
                write!(f, "{n}(")?;
                for (i, x) in a.iter().enumerate() {
                    if i > 0 {
                        write!(f, ", ")?;
                    }
                    write!(f, "{x}")?;
                }
                write!(f, ")")
            }
            Ast::Bin(op, l, r) => {
                let o = match op {
                    BinOp::Add => "+",
                    BinOp::Sub => "-",
                    BinOp::Mul => "*",
                    BinOp::Div => "/",
                };
                write!(f, "({l} {o} {r})")
            }
            Ast::Neg(x) => write!(f, "-{x}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct S;
    impl Scope for S {
        fn value(&self, n: &str) -> Option<f64> {
            match n {
                "n" => Some(100.0),
                "grab" => Some(10.0),
                _ => None,
            }
        }
        fn list(&self, n: &str) -> Vec<Option<f64>> {
            if n == "closes" {
                vec![Some(3.0), None, Some(9.0)]
            } else {
                vec![]
            }
        }
    }

    fn ev(s: &str) -> Option<f64> {
        eval(&parse(s).unwrap(), &S)
    }

    #[test]
    fn arithmetic_and_functions() {
        assert_eq!(ev("max(grab + 11, n - 45)"), Some(55.0));
        assert_eq!(ev("min(grab + 30, n - 1)"), Some(40.0));
        assert_eq!(ev("-5 + 2 * 3"), Some(1.0));
        assert_eq!(ev("(1 + 2) * 3"), Some(9.0));
        assert_eq!(ev("clamp(150, 0, n - 1)"), Some(99.0));
        assert_eq!(ev("closes[0]"), Some(3.0));
        assert_eq!(ev("closes[1]"), None);
        assert_eq!(ev("closes[7]"), None);
        assert_eq!(ev("last(closes)"), Some(9.0));
        assert_eq!(ev("len(closes)"), Some(2.0));
        assert_eq!(ev("missing + 1"), None);
        assert_eq!(ev("coalesce(missing, grab, 0)"), Some(10.0));
        assert_eq!(ev("1.5e1"), Some(15.0));
    }

    #[test]
    fn parse_errors() {
        assert!(parse("grab +").is_err());
        assert!(parse("foo(1)").unwrap_err().contains("unknown function"));
        assert!(parse("clamp(1)").unwrap_err().contains("3 argument"));
        assert!(parse("a b").is_err());
        assert!(parse("a $ b").is_err());
        let mut v = Vec::new();
        names(&parse("max(a, b[k]) + c.d").unwrap(), &mut v);
        assert_eq!(v, vec!["a", "b", "k", "c.d"]);
    }
}
