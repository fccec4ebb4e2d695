/*
 * transport: the byte link to the Pi. hal_uart.c implements it on USART1; a USB CDC
 * implementation can replace it at link time (same functions, nothing else changes).
 */
#ifndef TRANSPORT_H
#define TRANSPORT_H

#include <stdint.h>

void transport_init(void);
/* 1 and the next received byte, or 0 when none waits */
uint8_t transport_rx(uint8_t *byte);
/* 1 once after received bytes were lost (ring full or hardware overrun) */
uint8_t transport_take_overflow(void);
/* room in the transmit queue, in bytes */
uint8_t transport_tx_free(void);
/* queue one byte (call only when transport_tx_free() > 0) */
void transport_tx(uint8_t byte);
/* 1 when every queued byte has been handed to the hardware */
uint8_t transport_tx_empty(void);

#endif /* TRANSPORT_H */
