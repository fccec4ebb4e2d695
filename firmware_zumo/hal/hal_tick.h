/*
 * hal_tick: the 2 kHz sampling tick. Claims Timer3 (CTC on OCR3A) and TIMER3_COMPA_vect.
 * The ISR copies the encoder counts (so both wheels are sampled at the same instant) and
 * counts ticks; the main loop runs the core once per counted tick.
 */
#ifndef HAL_TICK_H
#define HAL_TICK_H

#include <stdint.h>

typedef struct {
    uint8_t count;     /* ticks since boot, wraps */
    uint16_t left;     /* encoder counts at the last tick */
    uint16_t right;
    uint16_t errors;
} hal_tick_sample_t;

void hal_tick_init(void);
/* the latest sample, read atomically */
void hal_tick_sample(hal_tick_sample_t *s);

#endif /* HAL_TICK_H */
