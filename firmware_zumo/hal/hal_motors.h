/*
 * hal_motors: the two DRV8838 motor drivers. Claims Timer1 (mode 8, ICR1 = 400, 20 kHz,
 * OC1A/OC1B outputs; no Timer1 interrupts) and pins PB1, PB2 (direction), PB5, PB6 (PWM).
 * Direction pin high = reverse (Pololu's convention). Registers are written only on change,
 * so the simavr harness sees one OCR write per new duty.
 */
#ifndef HAL_MOTORS_H
#define HAL_MOTORS_H

#include <stdint.h>

void hal_motors_init(void);
/* duty -400..400, sign = direction */
void hal_motors_set(int16_t left, int16_t right);

#endif /* HAL_MOTORS_H */
