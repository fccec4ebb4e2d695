/* motor_model: see motor_model.h for the model and who uses it. */
#include "motor_model.h"

#include <math.h>

#define TWO_PI 6.283185307179586

void motor_params_unset(motor_params_t *p) {
    /* no built-in numbers: every parameter comes from sim_harness/vehicle_model.toml (NaN = not given) */
    p->free_speed_mps = p->time_constant_s = p->stiction_mps = p->nominal_battery_mv = NAN;
    p->gain = p->wheel_radius_m = p->counts_per_rev = NAN;
}

int motor_params_complete(const motor_params_t *p) {
    return !(isnan(p->free_speed_mps) || isnan(p->time_constant_s) || isnan(p->stiction_mps) ||
             isnan(p->nominal_battery_mv) || isnan(p->gain) || isnan(p->wheel_radius_m) || isnan(p->counts_per_rev));
}

void motor_init(motor_state_t *s) {
    s->speed_mps = 0.0;
    s->angle_rad = 0.0;
    s->count = 0;
}

void motor_step(const motor_params_t *p, motor_state_t *s, int16_t duty, double battery_mv, double dt_s) {
    double v_ss = p->gain * ((double)duty / 400.0) * (battery_mv / p->nominal_battery_mv) * p->free_speed_mps;
    if (fabs(v_ss) < p->stiction_mps) v_ss = 0.0;
    /* exact discretisation of tau dv/dt = v_ss - v, and the exact angle integral over dt,
     * so the result does not depend on the step size the caller picks */
    double a = p->time_constant_s > 0.0 ? exp(-dt_s / p->time_constant_s) : 0.0;
    double v0 = s->speed_mps;
    double dist = v_ss * dt_s + (v0 - v_ss) * p->time_constant_s * (1.0 - a);
    s->speed_mps = v_ss + (v0 - v_ss) * a;
    s->angle_rad += dist / p->wheel_radius_m;
    s->count = (int32_t)floor(s->angle_rad / TWO_PI * p->counts_per_rev);
}

uint8_t motor_quadrature(int32_t count) {
    static const uint8_t phase_ab[4] = {0x0, 0x1, 0x3, 0x2}; /* (A,B): 00, 10, 11, 01 */
    return phase_ab[(uint32_t)count & 3u];
}
