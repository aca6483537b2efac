//! The statistics of every report, in one place: mean, standard deviation, the 95 % confidence
//! interval of a mean, and Welch's test. One denominator throughout: a standard deviation is
//! the sample's (n − 1), since what a report summarises (seeds, episodes, steps) is a sample of
//! what the recipe would give. The arithmetic is statrs's.

use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, StudentsT};
use statrs::statistics::Statistics;

/// The mean of `x` (NaN when empty).
pub fn mean(x: &[f64]) -> f64 {
    x.mean()
}

/// The sample standard deviation of `x` (n − 1): 0 for one value, NaN when empty.
pub fn sd(x: &[f64]) -> f64 {
    match x.len() {
        0 => f64::NAN,
        1 => 0.0,
        _ => x.std_dev(),
    }
}

/// [`mean`] and [`sd`].
pub fn mean_sd(x: &[f64]) -> (f64, f64) {
    (mean(x), sd(x))
}

/// The mean of `x` and the half-width of its 95 % confidence interval (Student's t with
/// n − 1 degrees of freedom; 0 for one value, NaN when empty).
pub fn mean_ci95(x: &[f64]) -> (f64, f64) {
    let (m, s) = mean_sd(x);
    if x.len() < 2 {
        return (m, if x.is_empty() { f64::NAN } else { 0.0 });
    }
    let n = x.len() as f64;
    let t = StudentsT::new(0.0, 1.0, n - 1.0).map_or(f64::NAN, |d| d.inverse_cdf(0.975));
    (m, t * s / n.sqrt())
}

/// The trailing moving average of `v` over `window` points (fewer at the start).
pub fn moving_average(v: &[f64], window: usize) -> Vec<f64> {
    (0..v.len())
        .map(|i| mean(&v[(i + 1).saturating_sub(window.max(1))..=i]))
        .collect()
}

/// Welch's unequal-variance t-test of two groups (e.g. one value per seed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Welch {
    pub a: String,
    pub b: String,
    pub mean_a: f64,
    pub mean_b: f64,
    pub sd_a: f64,
    pub sd_b: f64,
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided.
    pub p: f64,
}

/// Welch's test of `a` against `b`; `None` with fewer than two values in either, or no
/// spread in both.
pub fn welch(a_name: &str, a: &[f64], b_name: &str, b: &[f64]) -> Option<Welch> {
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    let ((ma, sa), (mb, sb)) = (mean_sd(a), mean_sd(b));
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (va, vb) = (sa * sa / na, sb * sb / nb);
    let se = (va + vb).sqrt();
    if se == 0.0 {
        return None;
    }
    let t = (ma - mb) / se;
    let df = (va + vb).powi(2) / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    let dist = StudentsT::new(0.0, 1.0, df).ok()?;
    Some(Welch {
        a: a_name.into(),
        b: b_name.into(),
        mean_a: ma,
        mean_b: mb,
        sd_a: sa,
        sd_b: sb,
        t,
        df,
        p: 2.0 * (1.0 - dist.cdf(t.abs())),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() < tol, "{a} against {b}");
    }

    /// The references are SciPy 1.x's: `np.std(x, ddof=1)`, `stats.t.ppf(0.975, 4)`,
    /// `stats.ttest_ind(a, b, equal_var=False)`.
    #[test]
    fn mean_sd_and_interval_match_scipy() {
        let x = [2.1, 2.5, 1.9, 3.2, 2.8];
        let (m, s) = mean_sd(&x);
        close(m, 2.5, 1e-12);
        close(s, 0.524_404_424_085_075_8, 1e-12);
        let (_, half) = mean_ci95(&x);
        close(half, 0.651_134_093_885_217_6, 1e-9);
        assert_eq!(mean_sd(&[4.0]), (4.0, 0.0));
        assert_eq!(mean_ci95(&[4.0]), (4.0, 0.0));
        assert!(mean(&[]).is_nan() && sd(&[]).is_nan() && mean_ci95(&[]).1.is_nan());
    }

    #[test]
    fn the_moving_average_trails() {
        assert_eq!(
            moving_average(&[1.0, 3.0, 5.0, 7.0], 2),
            [1.0, 2.0, 4.0, 6.0]
        );
        assert_eq!(moving_average(&[1.0, 3.0], 0), [1.0, 3.0]);
    }

    #[test]
    fn welch_matches_scipy() {
        let w = welch("a", &[1.0, 2.0, 3.0, 4.0], "b", &[3.0, 5.0, 7.0]).unwrap();
        close(w.t, -1.889_822_365_046_136, 1e-12);
        close(w.df, 3.234_718_826_405_868, 1e-9);
        close(w.p, 0.148_471_347_026_885_3, 1e-6);
        let w = welch("a", &[0.30, 0.31, 0.29], "b", &[0.10, 0.12, 0.11]).unwrap();
        close(w.t, 23.270_152_556_440_184, 1e-9);
        close(w.df, 4.0, 1e-9);
        close(w.p, 2.021_279_422_844_901e-5, 1e-8);
        assert!(welch("a", &[1.0], "b", &[1.0, 2.0]).is_none());
        assert!(welch("a", &[1.0, 1.0], "b", &[2.0, 2.0]).is_none());
    }
}
