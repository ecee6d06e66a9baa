//! Place-recognition metrics, exactly as LCDNet's evaluation computes them.
//!
//! Kept free of any pipeline code so that they can be checked by hand.

/// One point of a precision–recall curve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PrPoint {
    /// Accept scores at or above this.
    pub threshold: f32,
    pub precision: f64,
    pub recall: f64,
}

/// One query of Protocol 1: the best candidate's score (higher: more
/// similar), whether any true revisit exists, and whether the candidate is
/// one (within 4 m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Query1 {
    pub score: f32,
    pub has_loop: bool,
    pub correct: bool,
}

/// Protocol 1's curve, sweeping the threshold over every distinct score,
/// highest first. TP: accepted, a loop exists and the candidate is right.
/// FP: accepted and the candidate is wrong (loop or not). FN: rejected while
/// a loop exists. Precision is 1 when nothing is accepted. The curve starts
/// at (recall 0, precision 1), before anything is accepted.
pub fn protocol1_curve(queries: &[Query1]) -> Vec<PrPoint> {
    let mut q: Vec<Query1> = queries.to_vec();
    q.sort_by(|a, b| b.score.total_cmp(&a.score));
    let loops = q.iter().filter(|x| x.has_loop).count();
    let mut curve = vec![PrPoint {
        threshold: f32::INFINITY,
        precision: 1.0,
        recall: 0.0,
    }];
    let (mut tp, mut fp, mut accepted_loops) = (0usize, 0usize, 0usize);
    let mut i = 0;
    while i < q.len() {
        let t = q[i].score;
        while i < q.len() && q[i].score == t {
            let x = q[i];
            if x.has_loop {
                accepted_loops += 1;
            }
            if x.has_loop && x.correct {
                tp += 1;
            } else {
                fp += 1;
            }
            i += 1;
        }
        let fneg = loops - accepted_loops;
        curve.push(PrPoint {
            threshold: t,
            precision: if tp + fp > 0 {
                tp as f64 / (tp + fp) as f64
            } else {
                1.0
            },
            recall: if tp + fneg > 0 {
                tp as f64 / (tp + fneg) as f64
            } else {
                0.0
            },
        });
    }
    curve
}

/// AP = Σ (R_k − R_{k−1}) · P_k along a curve.
pub fn curve_ap(curve: &[PrPoint]) -> f64 {
    curve
        .windows(2)
        .map(|w| (w[1].recall - w[0].recall) * w[1].precision)
        .sum()
}

/// The best F1 along a curve.
pub fn max_f1(curve: &[PrPoint]) -> f64 {
    curve
        .iter()
        .map(|p| {
            if p.precision + p.recall > 0.0 {
                2.0 * p.precision * p.recall / (p.precision + p.recall)
            } else {
                0.0
            }
        })
        .fold(0.0, f64::max)
}

/// scikit-learn's `average_precision_score`: thresholds at every distinct
/// score (ties enter together), AP = Σ (R_n − R_{n−1}) · P_n. Also returns
/// the curve (subsampled to at most `keep` points, for plotting).
pub fn average_precision(scores: &[f32], labels: &[bool], keep: usize) -> (f64, Vec<PrPoint>) {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_unstable_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let positives = labels.iter().filter(|&&l| l).count();
    if positives == 0 {
        return (0.0, Vec::new());
    }
    let mut curve = vec![PrPoint {
        threshold: f32::INFINITY,
        precision: 1.0,
        recall: 0.0,
    }];
    let (mut tp, mut seen) = (0usize, 0usize);
    let mut ap = 0.0;
    let mut prev_recall = 0.0;
    let mut i = 0;
    while i < order.len() {
        let t = scores[order[i]];
        while i < order.len() && scores[order[i]] == t {
            tp += labels[order[i]] as usize;
            seen += 1;
            i += 1;
        }
        let p = tp as f64 / seen as f64;
        let r = tp as f64 / positives as f64;
        ap += (r - prev_recall) * p;
        prev_recall = r;
        curve.push(PrPoint {
            threshold: t,
            precision: p,
            recall: r,
        });
    }
    (ap, thin_curve(curve, keep))
}

/// At most about `keep` points of a curve, kept where precision or recall
/// moves (so the steep, high-precision start survives), with both ends.
pub fn thin_curve(curve: Vec<PrPoint>, keep: usize) -> Vec<PrPoint> {
    if curve.len() <= keep || keep < 2 {
        return curve;
    }
    let step = 2.0 / keep as f64;
    let mut out = vec![curve[0]];
    for p in &curve[1..] {
        let last = out[out.len() - 1];
        if (p.recall - last.recall).abs() >= step || (p.precision - last.precision).abs() >= step {
            out.push(*p);
        }
    }
    if let Some(l) = curve.last()
        && out.last() != Some(l)
    {
        out.push(*l);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(score: f32, has_loop: bool, correct: bool) -> Query1 {
        Query1 {
            score,
            has_loop,
            correct,
        }
    }

    #[test]
    fn protocol1_by_hand_with_a_tie() {
        // t=0.9: TP1 FP0 FN2 → P 1, R 1/3
        // t=0.8 (tie of a wrong loop and a no-loop): TP1 FP2 FN1 → P 1/3, R 1/2
        // t=0.5: TP2 FP2 FN0 → P 1/2, R 1
        // t=0.3: TP2 FP3 → P 2/5, R 1
        let qs = [
            q(0.8, false, false),
            q(0.9, true, true),
            q(0.3, false, false),
            q(0.8, true, false),
            q(0.5, true, true),
        ];
        let c = protocol1_curve(&qs);
        assert_eq!(c.len(), 5);
        let pr: Vec<(f64, f64)> = c.iter().map(|p| (p.precision, p.recall)).collect();
        let want = [
            (1.0, 0.0),
            (1.0, 1.0 / 3.0),
            (1.0 / 3.0, 0.5),
            (0.5, 1.0),
            (0.4, 1.0),
        ];
        for (a, b) in pr.iter().zip(&want) {
            assert!(
                (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12,
                "{pr:?}"
            );
        }
        let ap = curve_ap(&c);
        let by_hand = 1.0 / 3.0 + (0.5 - 1.0 / 3.0) / 3.0 + 0.5 * 0.5;
        assert!((ap - by_hand).abs() < 1e-12, "{ap} vs {by_hand}");
        assert!((max_f1(&c) - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn protocol1_edge_cases() {
        // nothing right: AP 0; nothing with a loop: recall stays 0
        assert_eq!(
            curve_ap(&protocol1_curve(&[
                q(0.5, true, false),
                q(0.4, false, false)
            ])),
            0.0
        );
        let perfect =
            protocol1_curve(&[q(0.9, true, true), q(0.8, true, true), q(0.1, false, false)]);
        assert!((curve_ap(&perfect) - 1.0).abs() < 1e-12);
        assert!((max_f1(&perfect) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn average_precision_matches_sklearn_with_ties() {
        // sklearn.metrics.average_precision_score([1,1,0,0,1], [.9,.8,.8,.5,.3])
        //   = 1/3·1 + 1/3·2/3 + 0 + 1/3·3/5 = 0.7555…
        let (ap, curve) = average_precision(
            &[0.9, 0.8, 0.8, 0.5, 0.3],
            &[true, true, false, false, true],
            100,
        );
        assert!((ap - (1.0 / 3.0 + 2.0 / 9.0 + 0.2)).abs() < 1e-12, "{ap}");
        assert_eq!(curve.len(), 5);
        // all tied: AP is the positive rate
        let (ap, _) = average_precision(&[0.5; 4], &[true, false, false, false], 100);
        assert!((ap - 0.25).abs() < 1e-12);
        // perfect ranking
        let (ap, _) = average_precision(&[3.0, 2.0, 1.0], &[true, true, false], 100);
        assert!((ap - 1.0).abs() < 1e-12);
    }
}
