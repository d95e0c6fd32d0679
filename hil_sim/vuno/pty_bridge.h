/* UART0 <-> pseudo-terminal bridge of our own (posix_openpt): a fresh path per run, client open/close
 * detection and the DTR line they move (for the UNO's auto-reset), output dropped while nobody listens,
 * baud mismatch warning. */
#ifndef VUNO_PTY_BRIDGE_H
#define VUNO_PTY_BRIDGE_H
#include <stddef.h>
#include <stdint.h>
#include "sim_avr.h"

typedef struct pty_bridge_t {
	avr_t *avr;
	int master;
	char slave_path[128];
	char link_path[1024];     /* symlink made for --pty, removed at exit */
	int connected;
	/* DTR as a serial port's driver moves it (a pty has no modem lines): an open raises it, a close drops it
	 * only when the port's termios has HUPCL (the client's setting, read from the master side). The UNO
	 * resets on DTR going up; the caller resets the AVR on each rise counted here. */
	int dtr;
	int dtr_rises;
	int hupcl_at_close;       /* HUPCL as the last client left it */
	uint8_t out[65536]; size_t out_len;
	uint8_t in[4096]; size_t in_head, in_len;
	uint64_t bytes_to_client, bytes_from_client, bytes_dropped;
	long last_client_baud, last_fw_baud, warned_client_baud, warned_fw_baud;
	int mismatch_checks;
	/* Simulated-time serial channel (`serial on`): the command channel replaces the pty. Bytes the host
	 * injects reach the UART at the cycle they are injected (then at the UART's own byte rate); bytes the
	 * AVR sends are captured with the cycle count of every 0x00 (a frame delimiter). Deterministic: no
	 * wall-clock path between the host and the AVR. */
	int channel;
	uint8_t ch_in[4096]; size_t ch_in_head, ch_in_len;
	uint8_t ch_out[8192]; size_t ch_out_len;
	uint64_t ch_delim_cycle[512]; size_t ch_delims;
	uint64_t ch_delim_total;  /* delimiters sent since start (run ... delim stops on a change) */
	uint64_t ch_dropped;      /* captured bytes lost because the host did not collect them */
	uint64_t (*clock)(void);  /* total cycles (continues across resets), set by the caller */
	/* Tap (`uart tap on`): a copy of both directions of the pty's traffic for the command channel, while
	 * the client keeps the port (a virtual bike watches the firmware's state: hil_sim/vbike.py). The AVR's
	 * output is copied whether or not a client listens. */
	int tap;
	uint8_t tap_out[8192]; size_t tap_out_len;  /* AVR -> client */
	uint8_t tap_in[2048]; size_t tap_in_len;    /* client -> AVR */
	uint64_t tap_dropped;                        /* bytes not copied: the command channel did not collect */
} pty_bridge_t;

int pty_bridge_open(pty_bridge_t *b, avr_t *avr, const char *link_path); /* 0 or -1 with errno message printed */
void pty_bridge_service(pty_bridge_t *b);  /* poll the pty: connection state, I/O; call from the main loop */
void pty_bridge_close(pty_bridge_t *b);
void pty_bridge_channel_feed(pty_bridge_t *b);                          /* injected bytes -> the RX line while it has room */
int pty_bridge_channel_send(pty_bridge_t *b, const uint8_t *p, size_t n); /* 0, or -1 when the queue is full */
long pty_bridge_firmware_baud(avr_t *avr); /* from UBRR0 and U2X0; 0 when the receiver is off */
#endif
