//! Reacher expert: operational-space control of the fingertip.
//!
//! ```text
//! e = target − tip,   ẋ = J q̇            (planar rows of the fingertip Jacobian)
//! τ = Jᵀ Λ (ω² e − 2ζω ẋ) + d q̇,   Λ = (J M⁻¹ Jᵀ + λI)⁻¹,   ctrl = τ / gear
//! ```
//! `d q̇` cancels the joints' damping; the gear is the actuators' 200.

use crate::experts::linalg::osc_torque;
use crate::policy::Policy;
use crate::tasks::AnyEnv;

const OMEGA: f64 = 12.0;
const ZETA: f64 = 1.0;
const GEAR: f64 = 200.0;
const JOINT_DAMPING: f64 = 1.0;
const SINGULAR_DAMPING: f64 = 1e-4;

/// Fingertip operational-space control.
#[derive(Debug, Clone, Copy, Default)]
pub struct ReacherExpert;

impl Policy for ReacherExpert {
    fn act(&mut self, env: &AnyEnv, out: &mut [f64]) {
        let AnyEnv::Reacher(env) = env else { return super::wrong_task(out) };
        let data = &env.sim.data;
        let nv = data.qvel().len();
        let (tip, target) = env.points();
        let (jacp, _) = data.jac_body(true, false, env.fingertip);
        let mut full = vec![0.0; nv * nv];
        if data.full_m(&mut full).is_err() {
            return out.fill(0.0);
        }
        // Arm dofs 0 and 1 only: the target's slide joints are not controlled.
        let jac = [jacp[0], jacp[1], jacp[nv], jacp[nv + 1]];
        let mass = [full[0], full[1], full[nv], full[nv + 1]];
        let qd = [data.qvel()[0], data.qvel()[1]];
        let xd = [jac[0] * qd[0] + jac[1] * qd[1], jac[2] * qd[0] + jac[3] * qd[1]];
        let f = [0, 1].map(|i| OMEGA * OMEGA * (target[i] - tip[i]) - 2.0 * ZETA * OMEGA * xd[i]);
        let tau = osc_torque(&jac, 2, &mass, 2, &f, SINGULAR_DAMPING, None);
        for i in 0..2 {
            out[i] = ((tau[i] + JOINT_DAMPING * qd[i]) / GEAR).clamp(-1.0, 1.0);
        }
    }
}
