/* ATmega2560 (Arduino Mega) outputs: twelve servo pulses straight from the compare units of the
 * four 16-bit timers (1, 3, 4, 5), fast PWM with TOP = ICR = 39999 at 0.5 µs per count: 50 Hz,
 * 0.5 µs resolution, no CPU time per pulse. Channel k is servo ID k+1 by default; pins in
 * docs/firmware.md. New widths and on/off changes are moved to the hardware only between the end
 * of the longest pulse and the period's end, so a pulse is never cut or stretched. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "board.h"
#include "hal.h"

#define CHANNELS 12
#define TOP 39999u             /* 20 ms in 0.5 µs counts */
#define WINDOW_LO 5100u        /* past the longest pulse: 2500 µs = 5000 counts */
#define WINDOW_HI (TOP - 2000u) /* a millisecond before the next period */
/* The motion step starts 8 ms into the period: its new widths reach the compare units in this
 * period's quiet part and go out at the next one, a period sooner. It has until WINDOW_HI (19 ms)
 * for the twelve channels' steps (about 2.2 ms) and the host's bytes taken between them: play's
 * traffic of a timed SYNC WRITE of twelve channels and a SYNC READ (162 bytes) takes about 3.5 ms of
 * the CPU (parsing costs about twice a byte's wire time at 1 Mbps), and at 15 ms in, as it was, a
 * burst landing on the step held later channels past the quiet part: their frames showed a period
 * late. */
#define STEP_AT 16000u

typedef struct {
    volatile uint16_t *ocr;
    volatile uint8_t *tccra;
    uint8_t com;   /* COMnx1: clear on compare match, set at BOTTOM */
    volatile uint8_t *ddr, *port;
    uint8_t pin;
    uint8_t timer; /* index into tcnt[] */
} out_t;

static volatile uint16_t *const tcnt[4] = {&TCNT1, &TCNT3, &TCNT4, &TCNT5};

/* In Arduino pin order: D2 D3 D5 D6 D7 D8 D11 D12 D13 D44 D45 D46 */
static const out_t outs[CHANNELS] = {
    {&OCR3B, &TCCR3A, 1 << COM3B1, &DDRE, &PORTE, 1 << PE4, 1},
    {&OCR3C, &TCCR3A, 1 << COM3C1, &DDRE, &PORTE, 1 << PE5, 1},
    {&OCR3A, &TCCR3A, 1 << COM3A1, &DDRE, &PORTE, 1 << PE3, 1},
    {&OCR4A, &TCCR4A, 1 << COM4A1, &DDRH, &PORTH, 1 << PH3, 2},
    {&OCR4B, &TCCR4A, 1 << COM4B1, &DDRH, &PORTH, 1 << PH4, 2},
    {&OCR4C, &TCCR4A, 1 << COM4C1, &DDRH, &PORTH, 1 << PH5, 2},
    {&OCR1A, &TCCR1A, 1 << COM1A1, &DDRB, &PORTB, 1 << PB5, 0},
    {&OCR1B, &TCCR1A, 1 << COM1B1, &DDRB, &PORTB, 1 << PB6, 0},
    {&OCR1C, &TCCR1A, 1 << COM1C1, &DDRB, &PORTB, 1 << PB7, 0},
    {&OCR5C, &TCCR5A, 1 << COM5C1, &DDRL, &PORTL, 1 << PL5, 3},
    {&OCR5B, &TCCR5A, 1 << COM5B1, &DDRL, &PORTL, 1 << PL4, 3},
    {&OCR5A, &TCCR5A, 1 << COM5A1, &DDRL, &PORTL, 1 << PL3, 3},
};

static uint16_t want[CHANNELS]; /* pulse in 0.5 µs counts; 0: no pulses */
static uint16_t have[CHANNELS]; /* what the compare unit has */

const uint16_t pwm_step_at = STEP_AT;
const uint16_t pwm_period_us = (TOP + 1) / 2;

void pwm_init(void)
{
    for (uint8_t i = 0; i < CHANNELS; i++) {
        *outs[i].port &= (uint8_t)~outs[i].pin; /* low when not driven by the timer */
        *outs[i].ddr |= outs[i].pin;
    }
    GTCCR = (1 << TSM) | (1 << PSRSYNC); /* hold the prescaler: start all four together */
    TCCR1A = 1 << WGM11;
    TCCR3A = 1 << WGM31;
    TCCR4A = 1 << WGM41;
    TCCR5A = 1 << WGM51;
    ICR1 = TOP;
    ICR3 = TOP;
    ICR4 = TOP;
    ICR5 = TOP;
    TCCR1B = (1 << WGM13) | (1 << WGM12) | (1 << CS11); /* mode 14, clock / 8 */
    TCCR3B = (1 << WGM33) | (1 << WGM32) | (1 << CS31);
    TCCR4B = (1 << WGM43) | (1 << WGM42) | (1 << CS41);
    TCCR5B = (1 << WGM53) | (1 << WGM52) | (1 << CS51);
    GTCCR = 0;
}

uint8_t hal_channel_count(void)
{
    return CHANNELS;
}

uint32_t hal_frame_us(void)
{
    return 20000;
}

static void service_channel(uint8_t i);

/* The width goes to the compare unit at once if the period is in its quiet part, so it goes out at
 * the next pulse start however long the rest of the motion step and the host's bytes take (the step
 * and a packet's work together can outlast the quiet part); else pwm_service moves it there. */
void hal_pwm(uint8_t channel, uint16_t pulse_x16)
{
    if (channel >= CHANNELS)
        return;
    want[channel] = pulse_x16 ? (uint16_t)((pulse_x16 + 4) >> 3) : 0;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { service_channel(channel); }
}

uint8_t hal_output_fault(uint8_t channel)
{
    (void)channel;
    return 0; /* the timer pins cannot fail in a way the chip could see */
}

uint8_t pwm_busy(void)
{
    return pwm_frames != 0;
}

/* A new width or on/off change of output i, in the quiet part of its timer's period. Interrupts
 * off (the callers'). */
static void service_channel(uint8_t i)
{
    const out_t *o = &outs[i];
    if (want[i] == have[i])
        return;
    uint16_t now = *tcnt[o->timer];
    if (now < WINDOW_LO || now > WINDOW_HI)
        return; /* a pulse may be under way: wait for the quiet part of the period */
    if (want[i]) {
        *o->ocr = (uint16_t)(want[i] - 1); /* high for OCR + 1 counts */
        *o->tccra |= o->com;
    } else {
        *o->tccra &= (uint8_t)~o->com;
    }
    have[i] = want[i];
}

/* Interrupts off throughout: the 1 kHz tick reads TCNT1, and a timer's 16-bit registers share one
 * TEMP byte, so its read between the halves of ours (TCNT1, OCR1x) would corrupt them. */
void pwm_service(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        for (uint8_t i = 0; i < CHANNELS; i++)
            service_channel(i);
    }
}
