/*
 * hal_encoders: quadrature decoding of both wheel encoders in their pin-change ISRs.
 * Claims: PCINT0_vect (PCINT4 only), INT6_vect, pins PB4, PE2 (left), PE6, PF0 (right).
 * Counts are int16 and wrap (the app extends them to int32): two bytes keep the ISRs short.
 * Written only by the encoder ISRs; the Timer3 ISR (hal_tick.c) copies them every tick.
 */
#ifndef HAL_ENCODERS_H
#define HAL_ENCODERS_H

#include <stdint.h>

extern volatile uint16_t hal_enc_left;
extern volatile uint16_t hal_enc_right;
extern volatile uint16_t hal_enc_errors;   /* both channels changed between two interrupts */

void hal_encoders_init(void);

#endif /* HAL_ENCODERS_H */
