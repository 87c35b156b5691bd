/* What main.c needs from the AVR side beyond the core's hal.h: start-up, received bytes, PWM
 * periods, and the periodic output service. common.c has the parts both boards share (UART,
 * millisecond tick, period count, EEPROM); pwm_m2560.c and pwm_m328p.c the outputs of each board. */
#ifndef BOARD_H
#define BOARD_H

#include <stdint.h>

void common_init(void);      /* UART, 1 kHz tick */
int16_t common_rx(void);     /* next received byte, or -1 */
uint8_t pwm_frames_take(void); /* PWM periods due for a motion step since the last call */
uint8_t common_rx_pending(void);

/* PWM periods due for a motion step, counted from the 1 kHz tick's interrupt when Timer1 passes
 * the board's pwm_step_at (pwm_*.c) in each period, taken by main (common.c) */
extern volatile uint8_t pwm_frames;
extern const uint16_t pwm_step_at;
extern const uint16_t pwm_period_us; /* Timer1's period, 0.5 µs a count: the board clock's step at each overflow */

/* main.c: the motion step due (a channel a call) and the output service: 1 while a step is under
 * way. The main loop runs it between the host's bytes, and common.c while the UART's send queue is
 * full or draining (a SYNC READ's answers take milliseconds to go out): otherwise a step due then
 * waited, and its goals showed a period late. Never calls hal_put. */
uint8_t board_background(void);

void pwm_init(void);
uint8_t pwm_busy(void);     /* work pending that must not wait for the next interrupt */
void pwm_service(void);      /* move new pulse widths and on/off changes to the hardware */

#endif
