/*
 * pil_main.c: processor-in-the-loop firmware for a generated rpod controller on QEMU's MPS2 boards
 * (mps2-an385 Cortex-M3, mps2-an386 Cortex-M4F, mps2-an500 Cortex-M7). Test-harness code, not flight code.
 *
 * The firmware boots once per campaign and serves step requests over UART0 (the CMSDK APB UART at
 * 0x40004000, QEMU `-serial`), so the Python plant (rpod.sil.pil) closes the loop through the controller
 * running on the emulated target. Link with startup_cortexm.c and mps2.ld (--specs=rdimon.specs: semihosting
 * is used only for exit()).
 *
 * Build-time parameters (all required):
 *   PIL_HEADER  the generated header, e.g. "rpod_policy.h"
 *   PIL_STEP    the entry point, e.g. rpod_policy_step
 *   PIL_N_IN, PIL_N_OUT  its input and output counts
 *   PIL_REAL    float or double (the generated precision)
 *
 * Protocol, little-endian, no padding:
 *   target -> host at boot:  "PIL1" u8 n_in u8 n_out u8 sizeof(PIL_REAL) u8 0
 *   host -> target 'S' u16 n, then n * n_in reals: step each state, then for each one the target replies
 *                  i32 status, n_out reals, u32 systick ticks, u32 stack bytes
 *   host -> target 'Q': exit(0) (QEMU ends with status 0)
 *   anything else: the target writes 'E' and exits with status 2.
 *
 * Per call the firmware measures
 *   - ticks: SysTick (processor clock) counts between just before and just after the call. Under
 *     `qemu -icount shift=0` the virtual clock advances 1 ns per executed instruction, so a tick is a fixed
 *     number of instructions (the board clock period in ns); the host converts and states the resolution.
 *   - stack: bytes of the stack the call wrote, by painting: PIL_PAINT_BYTES below the caller's stack
 *     pointer are filled with a pattern before the call and scanned from the far end after it.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include PIL_HEADER

/* ----------------------------------------------------------------------------- CMSDK APB UART0 */
#define UART0_BASE 0x40004000u
#define UART_DATA (*(volatile uint32_t *)(UART0_BASE + 0x00u))
#define UART_STATE (*(volatile uint32_t *)(UART0_BASE + 0x04u))
#define UART_CTRL (*(volatile uint32_t *)(UART0_BASE + 0x08u))
#define UART_BAUDDIV (*(volatile uint32_t *)(UART0_BASE + 0x10u))
#define UART_STATE_TXFULL 0x1u
#define UART_STATE_RXFULL 0x2u
#define UART_CTRL_TXEN 0x1u
#define UART_CTRL_RXEN 0x2u

/* ----------------------------------------------------------------------------- SysTick (ARMv7-M SCS) */
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYST_CSR_ENABLE 0x1u
#define SYST_CSR_CLKSOURCE_CPU 0x4u
#define SYST_MASK 0x00FFFFFFu   /* 24-bit down-counter */

/* Stack painting: the call may use at most this much stack below the caller's frame. */
#define PIL_PAINT_BYTES 16384u
#define PIL_PAINT_GAP 0u        /* nothing is kept below sp (AAPCS has no red zone, no interrupts run) */
#define PIL_PAINT_WORD 0xC5A5C5A5u

int main(void);

static void uart_init(void)
{
    UART_BAUDDIV = 16u; /* the smallest divider the CMSDK UART accepts; QEMU does not pace the link */
    UART_CTRL = UART_CTRL_TXEN | UART_CTRL_RXEN;
}

static void uart_put(uint8_t c)
{
    while ((UART_STATE & UART_STATE_TXFULL) != 0u) {
    }
    UART_DATA = c;
}

static uint8_t uart_get(void)
{
    while ((UART_STATE & UART_STATE_RXFULL) == 0u) {
    }
    return (uint8_t)(UART_DATA & 0xFFu);
}

static void put_bytes(const void *p, size_t n)
{
    const uint8_t *b = (const uint8_t *)p;
    size_t i;
    for (i = 0u; i < n; ++i) {
        uart_put(b[i]);
    }
}

static void get_bytes(void *p, size_t n)
{
    uint8_t *b = (uint8_t *)p;
    size_t i;
    for (i = 0u; i < n; ++i) {
        b[i] = uart_get();
    }
}

static uint32_t read_sp(void)
{
    uint32_t sp;
    __asm volatile("mov %0, sp" : "=r"(sp));
    return sp;
}

/* One call of the controller with its instruction ticks and its stack use. noinline: its frame (and so
 * the painted region) is the same for every call. */
__attribute__((noinline)) static int32_t measured_step(const PIL_REAL *in, PIL_REAL *out, uint32_t *ticks,
                                                       uint32_t *stack_bytes)
{
    volatile uint32_t *lo;
    volatile uint32_t *p;
    uint32_t sp = read_sp();
    uint32_t t0;
    uint32_t t1;
    int32_t status;
    lo = (volatile uint32_t *)(uintptr_t)((sp - PIL_PAINT_GAP - PIL_PAINT_BYTES) & ~3u);
    for (p = lo; p < (volatile uint32_t *)(uintptr_t)(sp - PIL_PAINT_GAP); ++p) {
        *p = PIL_PAINT_WORD;
    }
    t0 = SYST_CVR;
    status = PIL_STEP(in, out);
    t1 = SYST_CVR;
    *ticks = (t0 - t1) & SYST_MASK;
    for (p = lo; (p < (volatile uint32_t *)(uintptr_t)sp) && (*p == PIL_PAINT_WORD); ++p) {
    }
    /* bytes between the deepest written word and the caller's sp */
    *stack_bytes = sp - (uint32_t)(uintptr_t)p;
    return status;
}

int main(void)
{
    static const uint8_t hello[8] = {'P', 'I', 'L', '1', (uint8_t)PIL_N_IN, (uint8_t)PIL_N_OUT,
                                     (uint8_t)sizeof(PIL_REAL), 0u};
    uart_init();
    SYST_RVR = SYST_MASK;
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_ENABLE | SYST_CSR_CLKSOURCE_CPU;
    put_bytes(hello, sizeof hello);
    for (;;) {
        uint8_t cmd = uart_get();
        if (cmd == (uint8_t)'S') {
            uint16_t n;
            uint16_t k;
            get_bytes(&n, sizeof n);
            for (k = 0u; k < n; ++k) {
                PIL_REAL in[PIL_N_IN];
                PIL_REAL out[PIL_N_OUT];
                uint32_t ticks;
                uint32_t stack_bytes;
                int32_t status;
                get_bytes(in, sizeof in);
                memset(out, 0xA5, sizeof out); /* a stale output would show as a mismatch, never as a pass */
                status = measured_step(in, out, &ticks, &stack_bytes);
                put_bytes(&status, sizeof status);
                put_bytes(out, sizeof out);
                put_bytes(&ticks, sizeof ticks);
                put_bytes(&stack_bytes, sizeof stack_bytes);
            }
        } else if (cmd == (uint8_t)'Q') {
            exit(0);
        } else {
            uart_put((uint8_t)'E');
            exit(2);
        }
    }
}
