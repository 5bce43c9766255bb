/*
 * Relief LED controller firmware for an ATmega328P at 16 MHz (Arduino Nano /
 * Uno class boards), bare avr-libc: no Arduino core needed.
 *
 * Pins (Arduino Nano names in brackets), see ../PROTOCOL.md "Hardware":
 *   PB0 [D8]   WS2812 data, 24-LED ring = channels 0..23 (GRB, white: G=R=B=level)
 *   PD6 [D6]   strip 0 = channel 24, Timer0 OC0A fast PWM
 *   PD5 [D5]   strip 1 = channel 25, Timer0 OC0B fast PWM
 *   PB3 [D11]  strip 2 = channel 26, Timer2 OC2A fast PWM
 *   PD3 [D3]   strip 3 = channel 27, Timer2 OC2B fast PWM
 *   PB1 [D9]   camera trigger, active high
 *   UART0      115200 8N1 (U2X, UBRR 16: 117647 baud, +2.1 %)
 * Timer1 gives the 1 ms tick used by the watchdog and the trigger pulse.
 *
 * The protocol logic lives in protocol.c; this file only moves bytes and
 * copies levels to the pins. The ring refresh runs with interrupts off for
 * ~0.75 ms; the host sends one command at a time and waits for the reply,
 * which is sent only after the outputs are applied, so no byte is lost.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <util/delay.h>

#include "protocol.h"

#ifndef RELIEF_SERIAL
#define RELIEF_SERIAL "RLC-0001"
#endif

#define WS_PIN   PB0
#define TRIG_PIN PB1

/* ---- 1 ms tick ------------------------------------------------------- */

static volatile uint32_t g_ms;

ISR(TIMER1_COMPA_vect) { g_ms++; }

static uint32_t millis(void)
{
    uint8_t sreg = SREG;
    cli();
    uint32_t t = g_ms;
    SREG = sreg;
    return t;
}

/* ---- UART ------------------------------------------------------------ */

#define RX_SIZE 64u /* power of two */
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;

ISR(USART_RX_vect)
{
    uint8_t c = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if (next != rx_tail) { /* full: drop; the CRC check rejects the line */
        rx_buf[rx_head] = c;
        rx_head = next;
    }
}

static int rx_pop(void)
{
    if (rx_head == rx_tail) return -1;
    uint8_t c = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
    return c;
}

static void uart_write(const char *s, uint8_t n)
{
    while (n--) {
        while (!(UCSR0A & _BV(UDRE0)))
            ;
        UDR0 = (uint8_t)*s++;
    }
}

/* ---- WS2812 ---------------------------------------------------------- */

/*
 * 20 cycles (1.25 us) per bit at 16 MHz: high 5 cycles (0.31 us) for a 0,
 * 12 cycles (0.75 us) for a 1 (WS2812B: T0H 0.4+-0.15 us, T1H 0.8+-0.15 us).
 * Cycle numbers of each instruction are in the comments.
 */
static void ws2812_send(const uint8_t *grb, uint8_t n)
{
    uint8_t sreg = SREG;
    cli();
    uint8_t hi = PORTB | _BV(WS_PIN), lo = PORTB & (uint8_t)~_BV(WS_PIN);
    while (n--) {
        uint8_t byte = *grb++, bits = 8;
        __asm__ volatile(
            "1:                 \n\t"
            "out  %[port], %[hi] \n\t" /* 0: rise */
            "nop                \n\t" /* 1 */
            "nop                \n\t" /* 2 */
            "nop                \n\t" /* 3 */
            "sbrs %[byte], 7    \n\t" /* 4 (skip: 4-5) */
            "out  %[port], %[lo] \n\t" /* 5: fall for a 0 bit */
            "lsl  %[byte]       \n\t" /* 6 */
            "nop                \n\t" /* 7 */
            "nop                \n\t" /* 8 */
            "nop                \n\t" /* 9 */
            "nop                \n\t" /* 10 */
            "nop                \n\t" /* 11 */
            "out  %[port], %[lo] \n\t" /* 12: fall for a 1 bit */
            "nop                \n\t" /* 13 */
            "nop                \n\t" /* 14 */
            "nop                \n\t" /* 15 */
            "nop                \n\t" /* 16 */
            "dec  %[bits]       \n\t" /* 17 */
            "brne 1b            \n\t" /* 18-19 */
            : [byte] "+r"(byte), [bits] "+r"(bits)
            : [port] "I"(_SFR_IO_ADDR(PORTB)), [hi] "r"(hi), [lo] "r"(lo));
    }
    SREG = sreg;
    _delay_us(80); /* latch: > 50 us low before the next frame */
}

/* ---- outputs --------------------------------------------------------- */

static void pwm_init(void)
{
    DDRD |= _BV(PD6) | _BV(PD5) | _BV(PD3);
    DDRB |= _BV(PB3) | _BV(WS_PIN) | _BV(TRIG_PIN);
    TCCR0A = _BV(WGM01) | _BV(WGM00); /* fast PWM, outputs disconnected */
    TCCR0B = _BV(CS01) | _BV(CS00);   /* clk/64: 977 Hz */
    TCCR2A = _BV(WGM21) | _BV(WGM20);
    TCCR2B = _BV(CS22);               /* clk/64 */
}

/* Level 0 disconnects the compare output (pin held low by PORT); 1..255 is
 * non-inverting fast PWM with OCR = level (duty (level+1)/256). */
static void strip_set(uint8_t strip, uint8_t level)
{
    switch (strip) {
    case 0:
        OCR0A = level;
        TCCR0A = level ? (TCCR0A | _BV(COM0A1)) : (TCCR0A & (uint8_t)~_BV(COM0A1));
        break;
    case 1:
        OCR0B = level;
        TCCR0A = level ? (TCCR0A | _BV(COM0B1)) : (TCCR0A & (uint8_t)~_BV(COM0B1));
        break;
    case 2:
        OCR2A = level;
        TCCR2A = level ? (TCCR2A | _BV(COM2A1)) : (TCCR2A & (uint8_t)~_BV(COM2A1));
        break;
    default:
        OCR2B = level;
        TCCR2A = level ? (TCCR2A | _BV(COM2B1)) : (TCCR2A & (uint8_t)~_BV(COM2B1));
        break;
    }
}

static void apply_outputs(proto_t *p)
{
    if (p->trigger_active) PORTB |= _BV(TRIG_PIN);
    else PORTB &= (uint8_t)~_BV(TRIG_PIN);
    if (!p->outputs_dirty) return;
    uint8_t grb[PROTO_RING * 3];
    for (uint8_t i = 0; i < PROTO_RING; i++)
        grb[3 * i] = grb[3 * i + 1] = grb[3 * i + 2] = p->level[i];
    ws2812_send(grb, sizeof grb);
    for (uint8_t s = 0; s < PROTO_STRIPS; s++)
        strip_set(s, p->level[PROTO_RING + s]);
    p->outputs_dirty = 0;
}

int main(void)
{
    static proto_t proto;
    static char reply[PROTO_REPLY_MAX];

    /* Timer1 CTC, clk/64, OCR1A 249: 1 kHz tick */
    TCCR1A = 0;
    TCCR1B = _BV(WGM12) | _BV(CS11) | _BV(CS10);
    OCR1A = 249;
    TIMSK1 = _BV(OCIE1A);

    UCSR0A = _BV(U2X0);
    UBRR0 = 16;
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);

    pwm_init();
    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
    proto_init(&proto, RELIEF_SERIAL, millis());
    apply_outputs(&proto);

    for (;;) {
        int c = rx_pop();
        uint32_t now = millis();
        if (c >= 0) {
            uint8_t n = proto_feed(&proto, (uint8_t)c, now, reply);
            if (n) {
                apply_outputs(&proto);
                uart_write(reply, n);
            }
        }
        proto_tick(&proto, now);
        apply_outputs(&proto);
        /* idle until the next byte or the next 1 ms tick (race-free idiom) */
        cli();
        if (rx_head == rx_tail) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
