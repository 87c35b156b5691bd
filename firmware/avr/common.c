/* The AVR parts both boards share: USART0 to the host (interrupt-driven queues), the 1 kHz tick
 * on Timer2 behind hal_ms() (it also wakes the main loop to service the outputs, and lets the
 * board's PWM code count periods), the board clock behind hal_clock() (Timer1, the period's timer
 * on both boards: its overflows and its count), EEPROM, and a standalone show's flash area,
 * trigger and cue pins. */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <util/atomic.h>
#include <util/delay.h>

#include "board.h"
#include "hal.h"

#if defined(USART0_RX_vect)
#define RX_VECT USART0_RX_vect
#define UDRE_VECT USART0_UDRE_vect
#else
#define RX_VECT USART_RX_vect
#define UDRE_VECT USART_UDRE_vect
#endif

/* The standalone show (core/show.h): where its flash area lies (the host's writer, controller/bus/
 * board_show.py, has the same figures; the Makefile checks the firmware ends below it), the trigger
 * input (pull-up: a button or a contact to ground) and the cue output. */
#if defined(__AVR_ATmega2560__)
#define SHOW_ADDRESS 0x20000UL              /* 128 KB up to the stk500v2 bootloader's 8 KB: 120 KB */
#define SHOW_BYTES (0x3E000UL - SHOW_ADDRESS)
#define SHOW_PORT PORTA                     /* D22 trigger, D23 cue */
#define SHOW_DDR DDRA
#define SHOW_PIN PINA
#define TRIGGER_BIT PA0
#define CUE_BIT PA1
#else
#define SHOW_ADDRESS 0x4800UL               /* 18 KB up to Optiboot's 512 bytes: 13.5 KB */
#define SHOW_BYTES (0x7E00UL - SHOW_ADDRESS)
#define SHOW_PORT PORTD                     /* D2 trigger, D3 cue */
#define SHOW_DDR DDRD
#define SHOW_PIN PIND
#define TRIGGER_BIT PD2
#define CUE_BIT PD3
#endif

#ifndef RX_SIZE
#define RX_SIZE 128 /* powers of two */
#endif
#define TX_SIZE 64

static volatile uint8_t rx_buf[RX_SIZE], rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE], tx_head, tx_tail;
static uint8_t tx_pending; /* bytes went out since the last flush: TXC means something */
static volatile uint32_t ms;
static volatile uint32_t period_start; /* board clock, µs, at the start of the period under way */
volatile uint8_t pwm_frames;

ISR(RX_VECT)
{
    uint8_t c = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next != rx_tail) { /* a full queue drops the byte: the CRC then drops the packet */
        rx_buf[rx_head] = c;
        rx_head = next;
    }
}

ISR(UDRE_VECT)
{
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~(1 << UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1) & (TX_SIZE - 1));
}

/* A motion step is due once a period, when Timer1 (the period's timer on both boards) passes the
 * board's pwm_step_at: seen by the 1 kHz tick, so within a millisecond of it. */
static void pwm_tick(void)
{
    static uint8_t due = 1;
    if (TCNT1 < pwm_step_at) {
        due = 1;
    } else if (due) {
        due = 0;
        if (pwm_frames < 255)
            pwm_frames++;
    }
}

ISR(TIMER2_COMPA_vect)
{
    ms++;
    pwm_tick();
}

/* Timer1 at TOP: a period begins (the pulses rise) */
ISR(TIMER1_OVF_vect)
{
    period_start += pwm_period_us;
}

void common_init(void)
{
    UCSR0A = 1 << U2X0;
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00); /* 8N1 */
    UCSR0B = (1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0);
    TCCR2A = 1 << WGM21;                    /* CTC: 16 MHz / 128 / 125 = 1 kHz */
    TCCR2B = (1 << CS22) | (1 << CS20);
    OCR2A = 124;
    TIMSK2 = 1 << OCIE2A;
    TIMSK1 = 1 << TOIE1; /* the board clock: Timer1 starts with the outputs (pwm_init) at 0 */
    SHOW_DDR = (uint8_t)((SHOW_DDR & ~(1 << TRIGGER_BIT)) | (1 << CUE_BIT));
    SHOW_PORT = (uint8_t)((SHOW_PORT | (1 << TRIGGER_BIT)) & ~(1 << CUE_BIT));
}

uint8_t hal_show_byte(uint32_t offset)
{
    if (offset >= SHOW_BYTES)
        return 0xFF;
#if defined(__AVR_ATmega2560__)
    return pgm_read_byte_far(SHOW_ADDRESS + offset);
#else
    return pgm_read_byte((const uint8_t *)(uint16_t)(SHOW_ADDRESS + offset));
#endif
}

uint32_t hal_show_size(void)
{
    return SHOW_BYTES;
}

uint8_t hal_trigger(void)
{
    return !(SHOW_PIN & (1 << TRIGGER_BIT));
}

void hal_show_cue(uint8_t on)
{
    if (on)
        SHOW_PORT |= 1 << CUE_BIT;
    else
        SHOW_PORT &= (uint8_t)~(1 << CUE_BIT);
}

int16_t common_rx(void)
{
    if (rx_head == rx_tail)
        return -1;
    uint8_t c = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1) & (RX_SIZE - 1));
    return c;
}

uint8_t common_rx_pending(void)
{
    return rx_head != rx_tail;
}

uint8_t pwm_frames_take(void)
{
    uint8_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        n = pwm_frames;
        pwm_frames = 0;
    }
    return n;
}

void hal_put(uint8_t byte)
{
    uint8_t next = (uint8_t)((tx_head + 1) & (TX_SIZE - 1));
    while (next == tx_tail)
        board_background();
    tx_buf[tx_head] = byte;
    tx_head = next;
    UCSR0A = (uint8_t)((UCSR0A & (1 << U2X0)) | (1 << TXC0)); /* clear TXC: a byte is on its way */
    UCSR0B |= 1 << UDRIE0;
    tx_pending = 1;
}

void hal_flush(void)
{
    if (!tx_pending)
        return;
    while (tx_head != tx_tail || !(UCSR0A & (1 << TXC0)))
        board_background();
    tx_pending = 0;
}

void hal_set_baud(uint8_t code)
{
    static const uint32_t bauds[] = {9600, 57600, 115200, 1000000, 2000000};
    uint32_t baud = bauds[code < 5 ? code : 3];
    UBRR0 = (uint16_t)((F_CPU / 8 + baud / 2) / baud - 1); /* with U2X: 1 Mbps and 2 Mbps exact */
}

void hal_delay_2us(uint8_t n)
{
    while (n--)
        _delay_us(2);
}

uint32_t hal_ms(void)
{
    uint32_t v;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { v = ms; }
    return v;
}

/* Interrupts off: the 16-bit TCNT1 read shares the TEMP byte with the tick's (see pwm_*.c), and an
 * overflow not yet counted is seen by its flag (the count has just wrapped to a small value). */
void hal_clock(uint32_t *now_us, uint32_t *period_start_us)
{
    uint16_t t;
    uint32_t start;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        t = TCNT1;
        start = period_start;
        if ((TIFR1 & (1 << TOV1)) && t < 0x2000u)
            start += pwm_period_us;
    }
    *period_start_us = start;
    *now_us = start + (t >> 1);
}

uint8_t hal_ee_read(uint16_t address)
{
    return eeprom_read_byte((const uint8_t *)address);
}

uint8_t hal_ee_ready(void)
{
    return eeprom_is_ready() ? 1 : 0;
}

void hal_ee_write(uint16_t address, uint8_t value)
{
    eeprom_write_byte((uint8_t *)address, value);
}
