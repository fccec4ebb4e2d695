/* See world.h.  Each expression mirrors the numpy expression of sim_harness/world.py it replaces
 * (same operands, same order: IEEE arithmetic then gives the same bits); keep them in step. */
#include "world.h"

#include <math.h>

static const double PI = 3.141592653589793; /* math.pi */

/* motor_currents_a: d = min(|duty| / 400, 1); slip = max(0, 1 - |v| / max(d v_free, 1e-12)) */
static double motor_current_a(const world_params_t *p, double duty, double speed_mps) {
    double d = fabs(duty) / 400.0;
    if (!(d < 1.0)) d = 1.0;
    double denom = d * p->free_speed_mps;
    if (!(denom > 1e-12)) denom = 1e-12;
    double slip = 1.0 - fabs(speed_mps) / denom;
    if (!(slip > 0.0)) slip = 0.0;
    return d > 0.0 ? d * (p->motor_free_current_a + (p->motor_stall_current_a - p->motor_free_current_a) * slip)
                   : 0.0;
}

double world_battery_current_a(const world_params_t *p, double pwm_l, double pwm_r, double v_l, double v_r) {
    return p->electronics_current_a + (motor_current_a(p, pwm_l, v_l) + motor_current_a(p, pwm_r, v_r));
}

double world_battery_voltage_mv(const world_params_t *p, double drawn_mah, double current_a) {
    double soc = 1.0 - drawn_mah / p->capacity_mah;
    if (!(soc > 0.0)) soc = 0.0; /* max(0.0, soc) */
    return p->empty_mv + (p->full_mv - p->empty_mv) * soc - 1000.0 * current_a * p->internal_resistance_ohm;
}

int world_body_substep(const world_params_t *p, double *b, double v_l, double v_r, double *s0, double *c0) {
    const double dt = p->substep_s;
    double v = 0.5 * (v_l + v_r);
    double w = (v_r - v_l) / p->track_m;
    double yaw1 = b[WB_YAW] + w * dt;
    if (!(yaw1 >= -PI && yaw1 <= PI)) return 1;
    double s1 = sin(yaw1), c1 = cos(yaw1);
    double dx, dy;
    if (fabs(w) < 1e-9) { /* _unicycle_increments: a straight line */
        dx = v * dt * *c0;
        dy = v * dt * *s0;
    } else {
        dx = v / w * (s1 - *s0);
        dy = -(v / w * (c1 - *c0));
    }
    b[WB_X] += dx;
    b[WB_Y] += dy;
    b[WB_YAW] = yaw1;
    b[WB_V] = v;
    b[WB_OMEGA] = w;
    b[WB_ODOMETER] += fabs(v) * dt;
    *s0 = s1;
    *c0 = c1;
    return 0;
}
