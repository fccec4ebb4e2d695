/*
 * world: the simulated world's per-substep arithmetic in C (bodies and batteries), for the fleet
 * step of libzumo_emu (emu_step_world).  It is sim_harness/world.py's array code, operation for
 * operation and in the same order (unicycle_steps, battery_current_a, drawn_from_currents,
 * Battery.voltage_mv), so both give the same bits: the fleet step moved here because numpy's
 * per-call overhead on 10-element arrays cost more than the arithmetic.  Parameters come from
 * sim_harness/vehicle_model.toml through the Python caller; nothing here reads files.
 */
#ifndef WORLD_H
#define WORLD_H

#include <stdint.h>

typedef struct {
    double track_m;   /* wheel separation of the kinematics */
    double substep_s; /* body integration step */
    /* vehicle_model.toml [battery] (BatteryParams), free_speed_mps from [motor] */
    double capacity_mah, full_mv, empty_mv, electronics_current_a, motor_free_current_a, motor_stall_current_a,
        internal_resistance_ohm, free_speed_mps;
} world_params_t;

/* a body and its battery: the fields of world.Body and world.Battery, in this order */
enum { WB_X, WB_Y, WB_YAW, WB_V, WB_OMEGA, WB_ODOMETER, WB_DRAWN_MAH, WB_CURRENT_A, WB_N };

/* world.battery_current_a of one car: electronics plus both motors at (pwm, wheel speed) */
double world_battery_current_a(const world_params_t *p, double pwm_l, double pwm_r, double v_l, double v_r);

/* Battery.voltage_mv: the terminal voltage at `drawn_mah` under `current_a` */
double world_battery_voltage_mv(const world_params_t *p, double drawn_mah, double current_a);

/* One exact unicycle substep of one body (world.unicycle_step): advances b[WB_X..WB_ODOMETER] from the
 * wheel speeds; (*s0, *c0) are sin/cos of the heading before, updated for the next substep.  Returns 1
 * (b then holds no meaningful state) when the new heading leaves [-pi, pi]: world.py wraps it with
 * numpy's arctan2, whose last bit differs from libm's, so the caller leaves that body's step to it. */
int world_body_substep(const world_params_t *p, double *b, double v_l, double v_r, double *s0, double *c0);

#endif /* WORLD_H */
