//! Numbers as people read them in Curio's messages and tables.

/// `n` with the singular or plural noun: `1 class`, `2 classes`, `0 classes`.
pub fn count(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

/// `x` with `decimals` decimals, never `-0.0000`: a value that rounds to zero is printed
/// unsigned.
pub fn fixed(x: f64, decimals: usize) -> String {
    let s = format!("{x:.decimals$}");
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

/// [`fixed`] with a sign: `+0.0312`, `-0.0100`, and `0.0000` for what rounds to zero.
pub fn signed(x: f64, decimals: usize) -> String {
    let s = fixed(x, decimals);
    if s.starts_with('-') || s.chars().all(|c| c == '0' || c == '.') || x.is_nan() {
        s
    } else {
        format!("+{s}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn singular_plural_and_no_negative_zero() {
        assert_eq!(count(1, "class", "classes"), "1 class");
        assert_eq!(count(0, "class", "classes"), "0 classes");
        assert_eq!(count(3, "file", "files"), "3 files");
        assert_eq!(fixed(-0.00001, 4), "0.0000");
        assert_eq!(fixed(-0.0, 1), "0.0");
        assert_eq!(fixed(-0.25, 2), "-0.25");
        assert_eq!(fixed(0.12345, 3), "0.123");
        assert_eq!(fixed(f64::NAN, 2), "NaN");
        assert_eq!(signed(-0.00001, 4), "0.0000");
        assert_eq!(signed(0.03125, 3), "+0.031");
        assert_eq!(signed(-0.5, 1), "-0.5");
    }
}
