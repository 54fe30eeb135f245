/* One EMPC/airpath step of `lmpc bench peers` in C, as a C caller of an acados-generated solver does it:
 * set the initial state (lbx = ubx at stage 0), the stage parameters, the input bounds of the stages that
 * changed, solve, read u_0.  Built by acados_driver.py (`--io cstep`) next to the generated solver and
 * called through one ctypes call per step.  The acados functions are declared here with void pointers
 * (the same ABI as acados_c/ocp_nlp_interface.h); the generated solver's own functions
 * (<model>_acados_update_params, <model>_acados_solve) come in as function pointers. */
int ocp_nlp_constraints_model_set(void *config, void *dims, void *in, int stage, const char *field, void *value);
void ocp_nlp_out_get(void *config, void *dims, void *out, int stage, const char *field, void *value);

typedef int (*update_params_fn)(void *capsule, int stage, double *p, int np);
typedef int (*solve_fn)(void *capsule);

int lmpc_acados_step(void *config, void *dims, void *in, void *out, void *capsule,
                     update_params_fn update_params, solve_fn solve, int N, int np,
                     double *xa0, double *P, int n_bound_stages, const int *bound_stages,
                     double *lo, double *hi, int nu, double *u0)
{
    ocp_nlp_constraints_model_set(config, dims, in, 0, "lbx", xa0);
    ocp_nlp_constraints_model_set(config, dims, in, 0, "ubx", xa0);
    for (int k = 0; k <= N; k++)
        update_params(capsule, k, P + (long)k * np, np);
    for (int i = 0; i < n_bound_stages; i++) {
        int k = bound_stages[i];
        ocp_nlp_constraints_model_set(config, dims, in, k, "lbu", lo + (long)k * nu);
        ocp_nlp_constraints_model_set(config, dims, in, k, "ubu", hi + (long)k * nu);
    }
    int status = solve(capsule);
    ocp_nlp_out_get(config, dims, out, 0, "u", u0);
    return status;
}
