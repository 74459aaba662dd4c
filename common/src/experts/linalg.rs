//! Small dense linear algebra for the experts' controllers (matrices of at most 7×7, row-major).

/// Solves `A X = B` in place by Gaussian elimination with partial pivoting.
///
/// # Shapes
/// `a`: `[n, n]` (overwritten), `b`: `[n, m]` (overwritten with `X`).
/// Returns `false` when `A` is singular to working precision.
pub fn solve(a: &mut [f64], n: usize, b: &mut [f64], m: usize) -> bool {
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&i, &j| a[i * n + col].abs().total_cmp(&a[j * n + col].abs()))
            .unwrap_or(col);
        if a[pivot * n + col].abs() < 1e-12 {
            return false;
        }
        if pivot != col {
            for k in 0..n {
                a.swap(pivot * n + k, col * n + k);
            }
            for k in 0..m {
                b.swap(pivot * m + k, col * m + k);
            }
        }
        for row in col + 1..n {
            let f = a[row * n + col] / a[col * n + col];
            for k in col..n {
                a[row * n + k] -= f * a[col * n + k];
            }
            for k in 0..m {
                b[row * m + k] -= f * b[col * m + k];
            }
        }
    }
    for col in (0..n).rev() {
        for k in 0..m {
            let mut s = b[col * m + k];
            for j in col + 1..n {
                s -= a[col * n + j] * b[j * m + k];
            }
            b[col * m + k] = s / a[col * n + col];
        }
    }
    true
}

/// Operational-space force control: the joint torques `τ = Jᵀ Λ f + Nᵀ τ₀`, with the task-space
/// inertia `Λ = (J M⁻¹ Jᵀ + λ I)⁻¹` damped by `λ` near singularities, and `τ₀` (a secondary
/// torque, e.g. toward a preferred posture) projected through the dynamically consistent null
/// space `Nᵀ = I − Jᵀ Λ J M⁻¹` so that it never disturbs the task.
///
/// # Shapes
/// `jac`: `[k, n]` (the task rows over the controlled dofs), `mass`: `[n, n]`, `f`: `[k]`,
/// `tau0`: `[n]`; returns `[n]`.
pub fn osc_torque(
    jac: &[f64],
    k: usize,
    mass: &[f64],
    n: usize,
    f: &[f64],
    damping: f64,
    tau0: Option<&[f64]>,
) -> Vec<f64> {
    // X = M⁻¹ Jᵀ  [n, k]
    let mut x = vec![0.0; n * k];
    for r in 0..k {
        for c in 0..n {
            x[c * k + r] = jac[r * n + c];
        }
    }
    let mut m = mass.to_vec();
    if !solve(&mut m, n, &mut x, k) {
        return vec![0.0; n];
    }
    // A = J X + λ I  [k, k]
    let mut a = vec![0.0; k * k];
    for r in 0..k {
        for c in 0..k {
            a[r * k + c] = (0..n).map(|i| jac[r * n + i] * x[i * k + c]).sum::<f64>();
        }
        a[r * k + r] += damping;
    }
    // Task force Λ f, plus the part of τ₀ that the task would feel: Λ J M⁻¹ τ₀ = Λ Xᵀ τ₀.
    let mut rhs = f.to_vec();
    let mut tau = tau0.map_or_else(|| vec![0.0; n], <[f64]>::to_vec);
    if let Some(t0) = tau0 {
        let xt: Vec<f64> = (0..k).map(|r| (0..n).map(|i| x[i * k + r] * t0[i]).sum()).collect();
        let mut a2 = a.clone();
        let mut y = xt;
        if !solve(&mut a2, k, &mut y, 1) {
            return vec![0.0; n];
        }
        for c in 0..n {
            tau[c] -= (0..k).map(|r| jac[r * n + c] * y[r]).sum::<f64>();
        }
    }
    if !solve(&mut a, k, &mut rhs, 1) {
        return vec![0.0; n];
    }
    for c in 0..n {
        tau[c] += (0..k).map(|r| jac[r * n + c] * rhs[r]).sum::<f64>();
    }
    tau
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3×3 system solved by hand: x = [1, −2, 3].
    #[test]
    fn solves_by_hand() {
        let mut a = vec![2.0, 1.0, -1.0, -3.0, -1.0, 2.0, -2.0, 1.0, 2.0];
        let mut b = vec![-3.0, 5.0, 2.0];
        assert!(solve(&mut a, 3, &mut b, 1));
        for (x, e) in b.iter().zip([1.0, -2.0, 3.0]) {
            assert!((x - e).abs() < 1e-12, "{b:?}");
        }
    }

    /// With J = I and M = I the operational-space torque is f / (1 + λ).
    #[test]
    fn osc_identity() {
        let eye = [1.0, 0.0, 0.0, 1.0];
        let tau = osc_torque(&eye, 2, &eye, 2, &[1.0, -2.0], 0.0, None);
        assert_eq!(tau, vec![1.0, -2.0]);
    }
}

#[cfg(test)]
mod null_space_tests {
    use super::*;

    /// A secondary torque through the null space produces no task-space acceleration:
    /// J M⁻¹ (τ − Jᵀ Λ f) = 0 for a 1-row task on 2 dofs.
    #[test]
    fn null_space_torque_leaves_the_task_alone() {
        let jac = [1.0, 2.0];
        let mass = [2.0, 0.5, 0.5, 1.0];
        let tau = osc_torque(&jac, 1, &mass, 2, &[0.0], 0.0, Some(&[3.0, -1.0]));
        // M⁻¹ τ, then J of it.
        let mut m = mass.to_vec();
        let mut acc = tau.clone();
        assert!(solve(&mut m, 2, &mut acc, 1));
        let task_acc = jac[0] * acc[0] + jac[1] * acc[1];
        assert!(task_acc.abs() < 1e-12, "{task_acc}");
        assert!(tau.iter().any(|t| t.abs() > 0.1));
    }
}
