/*
 * motor_model: one Zumo 32U4 wheel (DC motor + 75.81:1 gearbox + wheel) and its quadrature
 * encoder, shared by the simavr target (zumo_sim.c) and the firmware emulator (emu.c) so the
 * two cannot drift apart. Parameters come from sim_harness/vehicle_model.toml (the Python
 * wrappers pass them in); nothing here reads files or clocks: time comes in as dt.
 *
 * Model (vehicle_model.toml [motor]): first-order lag towards
 *   v_ss = gain * (duty / 400) * (V_bat / V_nom) * free_speed,
 * with a dead zone: |v_ss| < stiction gives v_ss = 0.  v is the wheel surface speed [m/s].
 */
#ifndef MOTOR_MODEL_H
#define MOTOR_MODEL_H

#include <stdint.h>

typedef struct {
    double free_speed_mps;     /* surface speed at duty 400 and nominal battery */
    double time_constant_s;    /* first-order lag */
    double stiction_mps;       /* dead zone of the steady-state speed */
    double nominal_battery_mv; /* battery voltage at which free_speed_mps holds */
    double gain;               /* per-wheel variation (left_gain / right_gain) */
    double wheel_radius_m;
    double counts_per_rev;     /* encoder counts per wheel revolution (909.7) */
} motor_params_t;

typedef struct {
    double speed_mps;   /* wheel surface speed, + = forward */
    double angle_rad;   /* wheel angle, + = forward */
    int32_t count;      /* encoder count implied by angle_rad (floor) */
} motor_state_t;

/* all fields NaN; zumo_sim refuses to run until every one was given on its command line */
void motor_params_unset(motor_params_t *p);
int motor_params_complete(const motor_params_t *p);

void motor_init(motor_state_t *s);

/* advance one wheel by dt seconds with a signed duty (-400..400) and battery voltage [mV] */
void motor_step(const motor_params_t *p, motor_state_t *s, int16_t duty, double battery_mv, double dt_s);

/* quadrature phase of an encoder count: bit0 = channel A, bit1 = channel B.  Forward motion walks
 * (A,B) = 00 -> 10 -> 11 -> 01, so Pololu's decode count += (A ^ lastB) - (lastA ^ B) counts up. */
uint8_t motor_quadrature(int32_t count);

#endif /* MOTOR_MODEL_H */
