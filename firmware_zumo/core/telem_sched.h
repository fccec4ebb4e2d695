/*
 * telem_sched: decides on which 2 kHz ticks a telemetry frame is due. A phase accumulator adds
 * hz per tick and fires when it reaches 2000, so frames are exactly 2000 / hz ticks apart when
 * hz divides 2000 (50 Hz: 40 ticks) and average to hz otherwise (floor/ceil spacing).
 * The rate is the caller's configuration, passed to every step; a new rate restarts the phase
 * (telem_sched_init), the same rate keeps it.
 */
#ifndef TELEM_SCHED_H
#define TELEM_SCHED_H

#include <stdint.h>

typedef struct {
    uint16_t acc;
} telem_sched_t;

void telem_sched_init(telem_sched_t *t);
/* one tick at hz (1..100); returns 1 when a frame is due */
uint8_t telem_sched_step(telem_sched_t *t, uint8_t hz);

#endif /* TELEM_SCHED_H */
