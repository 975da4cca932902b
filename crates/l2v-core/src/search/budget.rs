//! The one budget of every anytime search: a number of rows scored and/or an instant, after
//! which the search stops with its best answer so far. No budget: the search is exact.

use std::time::Instant;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Budget {
    /// Stop once this many rows were scored (`l2v.max_evaluations`).
    pub max_evaluations: Option<u64>,
    /// Stop at this instant (`l2v.max_time_ms` after the scan started).
    pub deadline: Option<Instant>,
}

impl Budget {
    /// No limit: the search runs to its exact answer.
    pub const EXACT: Budget = Budget { max_evaluations: None, deadline: None };

    pub fn evaluations(n: u64) -> Budget {
        Budget { max_evaluations: Some(n), deadline: None }
    }

    /// `Some(n)`: at most `n` rows; `None`: exact.
    pub fn at_most(n: Option<usize>) -> Budget {
        Budget { max_evaluations: n.map(|n| n as u64), deadline: None }
    }

    pub fn until(deadline: Instant) -> Budget {
        Budget { max_evaluations: None, deadline: Some(deadline) }
    }

    /// Whether nothing limits the search (its answer is then exact).
    pub fn is_exact(&self) -> bool {
        self.max_evaluations.is_none() && self.deadline.is_none()
    }

    /// Rows that may still be scored after `evaluated` (`u64::MAX`: no row limit).
    pub fn rows_left(&self, evaluated: u64) -> u64 {
        self.max_evaluations.map_or(u64::MAX, |m| m.saturating_sub(evaluated))
    }

    /// Whether `more` rows may be scored after `evaluated` (reads the clock only with a
    /// deadline).
    pub fn allows(&self, evaluated: u64, more: u64) -> bool {
        self.rows_left(evaluated) >= more && !self.deadline.is_some_and(|d| Instant::now() >= d)
    }

    /// Whether the budget is spent after `evaluated` rows: not one more may be scored.
    pub fn spent(&self, evaluated: u64) -> bool {
        !self.allows(evaluated, 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn budgets_stop_where_they_say() {
        assert!(Budget::EXACT.is_exact() && !Budget::EXACT.spent(u64::MAX - 1));
        let b = Budget::evaluations(10);
        assert!(!b.is_exact() && !b.spent(9) && b.spent(10) && b.rows_left(4) == 6 && b.rows_left(11) == 0);
        assert!(b.allows(4, 6) && !b.allows(4, 7) && Budget::EXACT.allows(u64::MAX - 5, 5));
        assert_eq!(Budget::at_most(None), Budget::EXACT);
        assert_eq!(Budget::at_most(Some(3)), Budget::evaluations(3));
        assert!(Budget::until(Instant::now()).spent(0));
        assert!(!Budget::until(Instant::now() + Duration::from_secs(3600)).spent(0));
    }
}
