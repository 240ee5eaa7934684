fn main() {
    println!("sensorbox");
}
