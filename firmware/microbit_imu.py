# augbot's micro:bit IMU program (MicroPython). Flash it to the micro:bit that rides on the robot.
#
# On first use it asks for the compass calibration (tilt the board to light every LED), then
# prints one JSON object per line on the USB serial port (115200 baud), 50 times a second:
#   {"heading": 93, "accel_x": -12, "accel_y": 4, "accel_z": 1021, "timestamp": 81234}
# heading: compass degrees 0-360 clockwise; accel_*: milli-g; timestamp: ms since boot.
# augbot.codecs.microbit reads exactly this; keep the two in step.
from microbit import Image, accelerometer, compass, display, running_time, sleep

PERIOD_MS = 20  # 50 Hz
LINE = '{"heading": %d, "accel_x": %d, "accel_y": %d, "accel_z": %d, "timestamp": %d}'

if not compass.is_calibrated():
    compass.calibrate()
display.show(Image.HAPPY)

while True:
    start = running_time()
    x, y, z = accelerometer.get_values()
    print(LINE % (compass.heading(), x, y, z, start))
    spent = running_time() - start
    if spent < PERIOD_MS:
        sleep(PERIOD_MS - spent)
