/*
 * The first-order wheel model of sim_harness/vehicle_model.toml, for the C tests:
 *   tau dv/dt = v_ss - v,  v_ss = duty/400 * V_bat/7400 * 720 mm/s * gain, |v_ss| < 15 mm/s -> 0
 * and an ideal encoder (floor of travel / 0.1105 mm). The Python tests read the toml itself.
 */
#ifndef MOTOR_MODEL_H
#define MOTOR_MODEL_H

#include <math.h>
#include <stdint.h>

#define MODEL_TAU_S 0.035
#define MODEL_FREE_MMPS 720.0
#define MODEL_STICTION_MMPS 15.0
#define MODEL_NOMINAL_MV 7400.0
#define MODEL_MM_PER_COUNT (2.0 * M_PI * 16.0 / 909.7)
#define MODEL_DT_S 0.0005

typedef struct {
    double gain;
    double battery_mv;
    double v_mmps;
    double pos_mm;
} motor_model_t;

static inline void motor_model_init(motor_model_t *m, double gain, double battery_mv)
{
    m->gain = gain;
    m->battery_mv = battery_mv;
    m->v_mmps = 0;
    m->pos_mm = 0;
}

/* advance one 0.5 ms tick at this duty (20 sub-steps); returns the encoder total */
static inline int32_t motor_model_step(motor_model_t *m, int16_t duty)
{
    double vss = duty / 400.0 * m->battery_mv / MODEL_NOMINAL_MV * MODEL_FREE_MMPS * m->gain;
    if (fabs(vss) < MODEL_STICTION_MMPS) {
        vss = 0;
    }
    for (int i = 0; i < 20; i++) {
        m->v_mmps += (vss - m->v_mmps) / MODEL_TAU_S * (MODEL_DT_S / 20);
        m->pos_mm += m->v_mmps * (MODEL_DT_S / 20);
    }
    return (int32_t)floor(m->pos_mm / MODEL_MM_PER_COUNT);
}

#endif /* MOTOR_MODEL_H */
