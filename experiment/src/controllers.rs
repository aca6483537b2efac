//! Controllers as the reports compare them: a training's controller (its name without the
//! seed), and the best decentralized controller against the centralized one, by Welch's test.
//! The walk experiment and the walking study both use them.

use shared::run_config::PolicyKind;

/// A training's name without its `-<seed>` (the last part of digits alone): `tripod-2` and
/// `tripod-1-faults` are seeds of `tripod` and of `tripod-faults`.
pub fn controller_of(training: &str) -> String {
    let parts: Vec<&str> = training.split('-').collect();
    let seed = (parts.iter().enumerate().skip(1))
        .rev()
        .find(|(_, p)| !p.is_empty() && p.chars().all(|c| c.is_ascii_digit()));
    match seed {
        Some((i, _)) => (parts.iter().enumerate())
            .filter(|(j, _)| *j != i)
            .map(|(_, p)| *p)
            .collect::<Vec<_>>()
            .join("-"),
        None => training.to_string(),
    }
}

/// Welch's test of the decentralized controller with the highest mean against the
/// centralized one of the same recipe (`tripod-faults` against `centralized-faults`; else the
/// first centralized one), over `samples` of (policy, controller, value), one per seed. Only
/// controllers with two values or more take part (a test needs them).
pub fn best_against_centralized(
    samples: &[(PolicyKind, &str, f64)],
) -> Option<crate::stats::Welch> {
    let of = |controller: &str| -> Vec<f64> {
        (samples.iter())
            .filter(|s| s.1 == controller)
            .map(|s| s.2)
            .collect()
    };
    let mean = crate::stats::mean;
    let mut controllers: Vec<(PolicyKind, &str)> = Vec::new();
    for s in samples {
        if !controllers.contains(&(s.0, s.1)) {
            controllers.push((s.0, s.1));
        }
    }
    let best = (controllers.iter())
        .filter(|(p, c)| *p != PolicyKind::Centralized && of(c).len() >= 2)
        .max_by(|a, b| mean(&of(a.1)).total_cmp(&mean(&of(b.1))))?;
    let recipe = best.1.strip_prefix(best.0.name()).unwrap_or("");
    let centrals =
        || (controllers.iter()).filter(|(p, c)| *p == PolicyKind::Centralized && of(c).len() >= 2);
    let central = centrals()
        .find(|(p, c)| c.strip_prefix(p.name()) == Some(recipe))
        .or_else(|| centrals().next())?
        .1;
    crate::stats::welch(best.1, &of(best.1), central, &of(central))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The most robust decentralized recipe is tested against the centralized one of the same
    /// recipe, and a controller of one seed takes no part.
    #[test]
    fn the_best_decentralized_recipe_meets_its_centralized_twin() {
        use PolicyKind::{Centralized, Independent, Tripod};
        let samples = [
            (Tripod, "tripod", 0.30),
            (Tripod, "tripod", 0.32),
            (Tripod, "tripod-faults", 0.50),
            (Tripod, "tripod-faults", 0.54),
            (Independent, "independent-faults", 0.90),
            (Centralized, "centralized", 0.60),
            (Centralized, "centralized", 0.62),
            (Centralized, "centralized-faults", 0.40),
            (Centralized, "centralized-faults", 0.44),
        ];
        let w = best_against_centralized(&samples).unwrap();
        assert_eq!(
            (w.a.as_str(), w.b.as_str()),
            ("tripod-faults", "centralized-faults")
        );
        assert!((w.mean_a - 0.52).abs() < 1e-12 && (w.mean_b - 0.42).abs() < 1e-12);
        // Without its twin, the first centralized controller.
        let w = best_against_centralized(&samples[..7]).unwrap();
        assert_eq!(w.b, "centralized");
        assert!(best_against_centralized(&samples[..5]).is_none());
    }

    #[test]
    fn seeds_of_one_controller_are_grouped_by_its_name() {
        assert_eq!(controller_of("tripod-2"), "tripod");
        assert_eq!(controller_of("tripod-rand-12"), "tripod-rand");
        assert_eq!(controller_of("baseline"), "baseline");
        assert_eq!(controller_of("l-"), "l-");
        assert_eq!(controller_of("tripod-1-faults"), "tripod-faults");
    }
}
