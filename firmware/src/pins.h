// The UNO pin map, in one place (docs/architecture.md). Everything that touches a pin takes it from here.
#ifndef BIKE_PINS_H
#define BIKE_PINS_H
#include <avr/io.h>

// MPU6050 on the hardware TWI: SDA = A4 (PC4), SCL = A5 (PC5).
#define PIN_TWI_PORT PORTC
#define PIN_TWI_SDA_BIT 4
#define PIN_TWI_SCL_BIT 5
#define MPU6050_ADDR 0x68        // AD0 low

// Steering encoder: A on D2 (PD2, INT0), B on D3 (PD3, INT1); both channels interrupt: x4 decoding.
#define PIN_ENC_PIN PIND
#define PIN_ENC_PORT PORTD
#define PIN_ENC_DDR DDRD
#define PIN_ENC_A_BIT 2
#define PIN_ENC_B_BIT 3
// Internal pull-ups on A/B: 1 for open-collector encoders without external resistors. 0 by default: the
// encoder is taken as push-pull (as the virtual UNO models it; simavr reads an undriven pulled-up pin as 1,
// which hides the first edges of a push-pull source that starts low without being "raised").
#ifndef ENC_PULLUPS
#define ENC_PULLUPS 0
#endif

// Motor: PWM + DIR H-bridge (Cytron MD10C / MD13S style: PWM = speed, DIR = direction).
// PWM on D9 (PB1, OC1A, Timer1 fast PWM, TOP = ICR1); DIR on D8 (PB0): 1 = positive voltage = steer right.
#define PIN_MOTOR_DDR DDRB
#define PIN_MOTOR_PORT PORTB
#define PIN_MOTOR_PWM_BIT 1
#define PIN_MOTOR_DIR_BIT 0
#define MOTOR_PWM_TOP 799        // 16 MHz / (799 + 1) = 20 kHz, above hearing; 800 duty steps

// Profiling markers (docs/architecture.md): GPIOR0 = 0x80 | id opens region id, id closes it.
#define MARK_OPEN(id) (GPIOR0 = (uint8_t)(0x80 | (id)))
#define MARK_CLOSE(id) (GPIOR0 = (uint8_t)(id))
#define REGION_STEP 1            // the whole control step
#define REGION_I2C 2             // the MPU6050 burst on the bus: its start to its STOP (TWI_vect closes it)
#define REGION_CORE 3            // ControlStep::step
#define REGION_TELEMETRY 4       // building TELEMETRY (integer scaling of the core's state)
#define REGION_TELEMETRY_SEND 5  // encoding (CRC, COBS) and queueing TELEMETRY on the UART
#define REGION_I2C_WAIT 6        // the tick waiting for this tick's burst (250 and 500 Hz)

#endif
